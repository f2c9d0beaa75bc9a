"""AgentConfig presets, YAML and CLI resolution; the instruction vocabulary."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from graph_sim.formats import FormatError
from graph_sim.tokens import tokenize
from selfmon_ros.agent.config import AgentConfig, parse_overrides
from selfmon_ros.agent.vocab import EOS_ID, PAD_ID, UNK_ID, Vocabulary

# ---------------------------------------------------------------------------- presets


def test_paper_preset_is_the_supplement_and_the_defaults() -> None:
    cfg = AgentConfig.preset("paper")
    assert cfg == AgentConfig()
    assert (cfg.feature_dim, cfg.projected, cfg.word_embedding, cfg.hidden, cfg.max_words) == (2176, 1024, 256, 512, 80)
    assert (cfg.lr, cfg.batch_size, cfg.beam_size, cfg.loss_lambda) == (1e-4, 64, 15, 0.5)
    assert (cfg.arch, cfg.progress_monitor, cfg.feedback) == ("selfmon", True, "sample")
    assert cfg.view_dim == 2048


def test_compact_preset_fits_the_synthetic_features_and_takes_overrides() -> None:
    cfg = AgentConfig.preset("compact")
    assert cfg.feature_dim == 256 and cfg.hidden < AgentConfig().hidden and cfg.lr == 1e-3
    tweaked = AgentConfig.preset("compact", hidden=32, arch="follower")
    assert (tweaked.hidden, tweaked.arch, tweaked.projected) == (32, "follower", cfg.projected)
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        AgentConfig.preset("huge")
    with pytest.raises(ValueError, match="hiden"):
        AgentConfig.preset("compact", hiden=3)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("arch", "transformer", "arch must be one of"),
        ("feedback", "random", "feedback must be one of"),
        ("hidden", 0, "hidden must be >= 1"),
        ("feature_dim", 127, "feature_dim must hold the 128-d orientation code"),
        ("view_features", "resnet", "view_features must be one of"),
        ("weight_precision", "bfloat16", "weight_precision must be one of"),
        ("encoder_dropout", 1.0, r"encoder_dropout must be in \[0, 1\)"),
        ("loss_lambda", 1.5, "loss_lambda"),
        ("lr", 0.0, "lr must be > 0"),
    ],
)
def test_invalid_values_are_rejected(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        AgentConfig(**{field: value})


def test_to_dict_from_dict_round_trip() -> None:
    cfg = AgentConfig.preset("compact", seed=3, use_vision=False)
    assert AgentConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.replace(lr=0.5).lr == 0.5 and cfg.lr == 1e-3


# ---------------------------------------------------------------------------- YAML


def test_yaml_preset_plus_overrides(tmp_path: Path) -> None:
    path = tmp_path / "agent.yaml"
    path.write_text("preset: compact\nhidden: 96\nlr: 1e-4\nprogress_monitor: false\n")
    cfg = AgentConfig.from_yaml(path)
    assert cfg == AgentConfig.preset("compact", hidden=96, lr=1e-4, progress_monitor=False)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert AgentConfig.from_yaml(empty) == AgentConfig()


def test_yaml_unknown_key_names_key_and_file(tmp_path: Path) -> None:
    path = tmp_path / "typo.yaml"
    path.write_text("preset: compact\nhiden_size: 96\n")
    with pytest.raises(FormatError) as info:
        AgentConfig.from_yaml(path)
    assert info.value.field == "hiden_size" and info.value.file == str(path)
    assert str(path) in str(info.value) and "hiden_size" in str(info.value) and "unknown config key" in str(info.value)


@pytest.mark.parametrize(
    ("text", "field", "problem"),
    [
        ("hidden: big\n", "hidden", "expected int"),
        ("use_vision: 1\n", "use_vision", "expected bool"),
        ("preset: giant\n", "preset", "unknown preset"),
        ("arch: rnn\n", None, "arch must be one of"),
    ],
)
def test_yaml_bad_values_name_the_file(tmp_path: Path, text: str, field: str | None, problem: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(FormatError, match=problem) as info:
        AgentConfig.from_yaml(path)
    assert info.value.file == str(path) and info.value.field == field


def test_yaml_that_is_not_a_mapping_or_missing(tmp_path: Path) -> None:
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(FormatError, match="expected a mapping"):
        AgentConfig.from_yaml(path)
    with pytest.raises(FormatError, match="cannot read config file"):
        AgentConfig.from_yaml(tmp_path / "absent.yaml")


# ---------------------------------------------------------------------------- CLI


def parse(argv: list[str]) -> AgentConfig:
    parser = argparse.ArgumentParser()
    AgentConfig.add_cli_arguments(parser)
    return AgentConfig.from_cli(parser.parse_args(argv))


def test_cli_resolution_order(tmp_path: Path) -> None:
    path = tmp_path / "agent.yaml"
    path.write_text("preset: compact\nhidden: 96\nseed: 4\n")
    assert parse([]) == AgentConfig()
    assert parse(["--preset", "compact"]) == AgentConfig.preset("compact")
    assert parse(["--config", str(path)]) == AgentConfig.preset("compact", hidden=96, seed=4)
    # an explicit --preset replaces the file's preset; the file's keys still apply; --set wins last
    cfg = parse(["--preset", "paper", "--config", str(path), "--set", "seed=9", "--set", "arch=follower"])
    assert cfg == AgentConfig.preset("paper", hidden=96, seed=9, arch="follower")


def test_cli_set_errors_name_the_key() -> None:
    with pytest.raises(FormatError, match="hiddn") as info:
        parse(["--set", "hiddn=3"])
    assert info.value.file == "--set" and info.value.field == "hiddn"
    with pytest.raises(FormatError, match="expected KEY=VALUE"):
        parse(["--set", "hidden"])
    with pytest.raises(FormatError, match="expected int"):
        parse(["--set", "hidden=3.5"])
    assert parse_overrides(["lr=1e-3", "use_vision=false", "device=cuda:0"]) == {
        "lr": "1e-3",
        "use_vision": False,
        "device": "cuda:0",
    }
    assert parse(["--set", "lr=1e-3"]).lr == 1e-3


# ---------------------------------------------------------------------------- vocabulary

TRAIN_TEXTS = ["Walk past the sofa, then stop.", "Turn left at the sofa.", "Walk into the kitchen and stop..."]


def test_vocabulary_specials_and_order() -> None:
    vocab = Vocabulary.build(TRAIN_TEXTS)
    assert vocab.words[:3] == ["<pad>", "<unk>", "<eos>"]
    assert (PAD_ID, UNK_ID, EOS_ID) == (0, 1, 2)
    # most frequent first ("the" x3), ties alphabetical
    assert vocab.words[3] == "the"
    assert vocab.words[4:8] == [".", "sofa", "stop", "walk"]
    assert "..." in vocab and "," in vocab and len(vocab) == len(set(vocab.words))
    assert Vocabulary.build(TRAIN_TEXTS) == vocab  # deterministic
    frequent = Vocabulary.build(TRAIN_TEXTS, min_count=2)
    assert "kitchen" not in frequent and "sofa" in frequent


def test_encode_unknown_words_and_eos() -> None:
    vocab = Vocabulary.build(TRAIN_TEXTS)
    ids, truncated = vocab.encode("Walk past the piano.")
    assert not truncated and ids[-1] == EOS_ID and len(ids) == 6
    assert ids[3] == UNK_ID and vocab.decode(ids) == ["walk", "past", "the", "<unk>", "."]
    assert vocab.encode("") == ([EOS_ID], False)


def test_encode_truncates_to_max_words_with_eos_last() -> None:
    words = [f"w{i}" for i in range(100)]
    vocab = Vocabulary.build([" ".join(words)])
    ids, truncated = vocab.encode(" ".join(words))
    assert truncated and len(ids) == 80 and ids[-1] == EOS_ID
    assert vocab.decode(ids) == words[:79]
    exact, cut = vocab.encode(" ".join(words[:79]))
    assert not cut and len(exact) == 80
    assert vocab.encode(" ".join(words[:80]))[1]  # 80 words + <eos> does not fit
    short, cut = vocab.encode(" ".join(words), max_words=5)
    assert cut and len(short) == 5 and vocab.decode(short) == words[:4]


def test_vocabulary_round_trip() -> None:
    vocab = Vocabulary.build(TRAIN_TEXTS, max_words=40)
    restored = Vocabulary.from_dict(vocab.to_dict())
    assert restored == vocab and restored.max_words == 40
    for text in TRAIN_TEXTS:
        assert restored.encode(text) == vocab.encode(text)
        assert vocab.decode(vocab.encode(text)[0]) == tokenize(text)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ([], "vocabulary"),
        ({"words": ["a", "b"]}, "words"),
        ({"words": ["<pad>", "<unk>", "<eos>", "a", "a"]}, "words"),
        ({"words": ["<pad>", "<unk>", "<eos>"], "max_words": 0}, "max_words"),
    ],
)
def test_vocabulary_from_bad_dict_names_source_and_field(data: object, field: str) -> None:
    with pytest.raises(FormatError) as info:
        Vocabulary.from_dict(data, source="ckpt.pt")
    assert info.value.file == "ckpt.pt" and info.value.field == field
