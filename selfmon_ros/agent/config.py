"""Every knob of the self-monitoring agent in one dataclass, with presets, YAML and CLI.

Resolution order (later wins): dataclass defaults (= the ``paper`` preset) -> the chosen
preset -> the YAML file's keys -> ``--set key=value`` pairs. A YAML file may name its
own ``preset:``; an explicit ``--preset`` on the command line overrides it.

``paper`` has the supplement's dimensions exactly (README, "The agent"). ``compact`` is
sized for two CPU cores on the synthetic benchmark (candidate features 128 + 128): every
width shrinks 4-8x, which cuts a training step ~30x with the same architecture. It departs
from the paper in lr 1e-3 (the smaller network tolerates it and converges in a
CPU-affordable number of iterations) and dropout 0.25 (less capacity to regularise).

For the image-free feature sources set ``feature_dim`` to D + 128: ``geometry`` 146,
``orientation`` 128. ``max_steps`` is 10 in both presets: the paper's follower decodes at
most 10 panoramic steps, and R2R reference paths have 4-6 hops, so 10 leaves room for detours.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import yaml

from graph_sim.features import FEATURE_SOURCES
from graph_sim.formats import FormatError
from graph_sim.panorama import ORIENTATION_DIM

ARCHS = ("selfmon", "follower")
FEEDBACKS = ("sample", "teacher", "argmax")
MONITOR_ATTENTIONS = ("absolute", "relative")
MONITOR_GRADIENTS = ("shared", "monitor")
FLOAT32 = "float32"
WEIGHT_PRECISIONS = (FLOAT32, "float16", "int8")  # how inference stores weights: selfmon_ros.agent.folded
PRESET_KEY = "preset"  # the YAML key that names a preset; not a config field
POSITIVE_FIELDS = (
    "word_embedding hidden max_words projected batch_size iterations max_steps eval_every beam_size min_word_count"
).split()


@dataclass
class AgentConfig:
    """Model, training and inference settings; the defaults are the paper's."""

    # model
    arch: str = "selfmon"  # "selfmon" (co-grounding decoder) | "follower" (Speaker-Follower baseline)
    progress_monitor: bool = True  # ablation switch (selfmon only)
    # How the monitor reads the text attention: "absolute" (the paper: alpha by word index, padded
    # to max_words) or "relative" (alpha summed into max_words bins of word index / instruction
    # length, so "near the end" is the same input for a short and a long instruction).
    monitor_attention: str = "absolute"
    # What the monitor's MSE trains: "shared" (the paper: every weight its inputs come from) or
    # "monitor" (its own two layers only; the grounding learns from the action loss alone).
    monitor_gradient: str = "shared"
    # The progress target is 1 within this many metres of the goal (the paper: 3, the success
    # radius; 0: it rises all the way to the goal). See graph_sim.env.progress_target.
    progress_radius: float = 3.0
    use_vision: bool = True  # False: zero the view part of candidate features (orientation kept)
    use_language: bool = True  # False: every instruction becomes a single <eos> (language-blind)
    word_embedding: int = 256
    hidden: int = 512
    max_words: int = 80
    feature_dim: int = 2176  # candidate feature size (view feature D + 128 orientation)
    view_features: str = "tsv"  # the graph_sim.features source the agent was trained on
    projected: int = 1024  # g(v) output size
    encoder_dropout: float = 0.5
    feature_dropout: float = 0.5  # the Dropout inside g
    # vocabulary
    min_word_count: int = 5  # R2R's threshold; rarer training words map to <unk>
    # training
    lr: float = 1e-4
    batch_size: int = 64
    iterations: int = 20000
    max_steps: int = 10
    loss_lambda: float = 0.5  # loss = lambda * CE + (1 - lambda) * MSE(progress)
    feedback: str = "sample"  # "sample" (paper) | "teacher" | "argmax"
    eval_every: int = 500
    seed: int = 0
    device: str = "cpu"
    # inference
    beam_size: int = 15
    # Beam search stops expanding a beam that can no longer win: scores only fall with each
    # step, so a beam at or below its episode's best finished score never overtakes it. The
    # final path is the same in exact arithmetic (a different batching can move float32
    # results in their last bits); the leaderboard trajectory, every viewpoint expanded, is
    # shorter. False (the paper's search): every beam runs to its STOP or the step limit.
    beam_early_stop: bool = False
    # How inference stores the decoder's weights (CPU): float32, or float16 / int8 for fewer
    # bytes read per step at some rounding (selfmon_ros.agent.folded). Training is float32.
    weight_precision: str = "float32"

    def __post_init__(self) -> None:
        self.validate()

    # -- construction ----------------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> AgentConfig:
        """A named preset (``paper`` | ``compact``) with field overrides applied."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
        values = {**PRESETS[name], **overrides}
        unknown = sorted(set(values) - field_names())
        if unknown:
            raise ValueError(f"unknown config key(s) {unknown} for preset {name!r}")
        return cls(**values)

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "<dict>", base: AgentConfig | None = None) -> AgentConfig:
        """Apply ``values`` (an optional ``preset`` key plus fields) over ``base`` or a preset.

        Values are checked against the field types; errors name ``source`` and the key.
        """
        if not isinstance(values, dict):
            raise FormatError(source, None, None, f"expected a mapping of config keys, got {type(values).__name__}")
        values = dict(values)
        preset_name = values.pop(PRESET_KEY, None)
        if preset_name is not None:
            if preset_name not in PRESETS:
                raise FormatError(
                    source, None, PRESET_KEY, f"unknown preset {preset_name!r}; choose one of {sorted(PRESETS)}"
                )
            base = cls.preset(preset_name)
        base = base if base is not None else cls()
        known = field_names()
        for key in values:
            if key not in known:
                raise FormatError(source, None, key, f"unknown config key; known keys: {', '.join(sorted(known))}")
        types = field_types()
        coerced = {key: _coerce(value, types[key], source, key) for key, value in values.items()}
        try:
            return dataclasses.replace(base, **coerced)
        except ValueError as err:
            raise FormatError(source, None, None, str(err)) from None

    @classmethod
    def from_yaml(cls, path: str | Path, base: AgentConfig | None = None) -> AgentConfig:
        """Load a YAML file: an optional ``preset:`` key plus field overrides."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as err:
            raise FormatError(str(path), None, None, f"cannot read config file: {err.strerror}") from None
        try:
            values = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise FormatError(str(path), None, None, f"not valid YAML: {err}") from None
        return cls.from_dict(values if values is not None else {}, source=str(path), base=base)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **overrides: Any) -> AgentConfig:
        """A copy with fields changed (validated like every other construction)."""
        return self.from_dict(overrides, source="<overrides>", base=self)

    # -- command line ----------------------------------------------------------------
    @staticmethod
    def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
        """``--preset NAME``, ``--config FILE`` and repeated ``--set key=value``."""
        parser.add_argument(
            "--preset", choices=sorted(PRESETS), help="start from this preset (default: the config file's, else paper)"
        )
        parser.add_argument(
            "--config", type=Path, metavar="FILE", help="YAML file with an optional 'preset:' key and config overrides"
        )
        add_set_argument(parser, "override one config field (YAML value syntax); repeatable")

    @classmethod
    def from_cli(cls, args: argparse.Namespace) -> AgentConfig:
        """Resolve preset -> config file -> ``--set`` pairs from parsed arguments."""
        preset_name = getattr(args, "preset", None)
        config_file = getattr(args, "config", None)
        file_values: dict[str, Any] = {}
        if config_file is not None:
            # Validate the whole file (including its preset) before the CLI preset overrides it.
            cls.from_yaml(config_file)
            file_values = yaml.safe_load(Path(config_file).read_text()) or {}
            if preset_name is None:
                preset_name = file_values.get(PRESET_KEY)
            file_values.pop(PRESET_KEY, None)
        cfg = cls.preset(preset_name or "paper")
        if file_values:
            cfg = cls.from_dict(file_values, source=str(config_file), base=cfg)
        set_values = parse_overrides(getattr(args, "overrides", None) or [])
        if set_values:
            if PRESET_KEY in set_values:
                raise FormatError("--set", None, PRESET_KEY, "use --preset to choose a preset")
            cfg = cls.from_dict(set_values, source="--set", base=cfg)
        return cfg

    # -- checks ----------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ValueError naming the first field whose value cannot work."""
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}, got {self.arch!r}")
        if self.feedback not in FEEDBACKS:
            raise ValueError(f"feedback must be one of {FEEDBACKS}, got {self.feedback!r}")
        if self.monitor_attention not in MONITOR_ATTENTIONS:
            raise ValueError(f"monitor_attention must be one of {MONITOR_ATTENTIONS}, got {self.monitor_attention!r}")
        if self.monitor_gradient not in MONITOR_GRADIENTS:
            raise ValueError(f"monitor_gradient must be one of {MONITOR_GRADIENTS}, got {self.monitor_gradient!r}")
        if self.weight_precision not in WEIGHT_PRECISIONS:
            raise ValueError(f"weight_precision must be one of {WEIGHT_PRECISIONS}, got {self.weight_precision!r}")
        if not self.progress_radius >= 0.0:
            raise ValueError(f"progress_radius must be >= 0 metres, got {self.progress_radius}")
        for name in POSITIVE_FIELDS:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.feature_dim < ORIENTATION_DIM:
            raise ValueError(f"feature_dim must hold the {ORIENTATION_DIM}-d orientation code, got {self.feature_dim}")
        if self.view_features not in FEATURE_SOURCES:
            raise ValueError(f"view_features must be one of {FEATURE_SOURCES}, got {self.view_features!r}")
        for name in ("encoder_dropout", "feature_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0.0 <= self.loss_lambda <= 1.0:
            raise ValueError(f"loss_lambda must be in [0, 1], got {self.loss_lambda}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")

    @property
    def view_dim(self) -> int:
        """Width of the visual part of a candidate feature (the rest is orientation)."""
        return self.feature_dim - ORIENTATION_DIM


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "compact": {
        "word_embedding": 64,
        "hidden": 128,
        "projected": 128,
        "feature_dim": 256,
        "view_features": "synthetic",
        "encoder_dropout": 0.25,
        "feature_dropout": 0.25,
        "min_word_count": 1,
        "lr": 1e-3,
        "iterations": 3000,
        "eval_every": 250,
        "beam_size": 5,
    },
}


def field_names() -> set[str]:
    return {f.name for f in fields(AgentConfig)}


def field_types() -> dict[str, type]:
    """The runtime type of each field, from its default value (annotations are strings)."""
    defaults = AgentConfig.__dataclass_fields__
    return {name: type(f.default) for name, f in defaults.items()}


def add_set_argument(parser: argparse.ArgumentParser, help_text: str) -> None:
    """Repeated ``--set KEY=VALUE`` into ``args.overrides`` (read with :func:`parse_overrides`)."""
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help_text)


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """``["lr=1e-3", "arch=follower"]`` -> ``{"lr": 0.001, "arch": "follower"}`` (YAML scalars)."""
    values: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise FormatError("--set", None, pair, "expected KEY=VALUE")
        try:
            values[key] = yaml.safe_load(raw) if raw.strip() else raw
        except yaml.YAMLError as err:
            raise FormatError("--set", None, key, f"value {raw!r} is not a YAML scalar: {err}") from None
    return values


def _coerce(value: Any, kind: type, source: str, key: str) -> Any:
    """Check ``value`` against a field's type; ints are accepted for floats, nothing else converts."""
    if kind is bool:
        if isinstance(value, bool):
            return value
    elif kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif kind is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # PyYAML reads "1e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
    elif kind is str:
        if isinstance(value, str):
            return value
    raise FormatError(source, None, key, f"expected {kind.__name__}, got {value!r}")
