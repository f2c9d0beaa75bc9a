"""Training the self-monitoring agent: one plain loop, top to bottom.

Each iteration takes a batch of ``batch_size`` training instructions, rolls the agent out
in :class:`graph_sim.env.BatchEnv` for at most ``max_steps`` moves and takes one Adam step
on the paper's loss

    loss = lambda * CE(logits, teacher action) + (1 - lambda) * MSE(progress, target),

both terms averaged over every (episode, step) pair before the episode ended (without a
progress monitor the loss is the cross-entropy alone). The next action comes from
``feedback``: sampled from the policy (the paper), the teacher's, or the argmax. Every
``eval_every`` iterations (and at the end) the agent decodes every validation split
greedily, all graph_sim metrics are computed, a row is appended to ``log.csv`` and
``log.jsonl``, ``last.pt`` is written and, if the selection split's SR (ties: SPL) is the
best so far, ``best.pt`` too. The data is any R2R-format set of files
(:class:`TrainingData`); in a dataset directory val_unseen selects, else val_seen.

Data loading: every panorama the splits use is decoded from the feature TSV (or computed,
for the geometry and orientation sources) once, at start-up, into a dictionary of arrays,
so an environment step is table look-ups plus the candidate feature assembly; the time
spent in the environment, in batching, and in the model (forward, backward, optimizer,
gradient exchange) is measured and logged, with the load times, the language statistics
(:func:`language_report`) and the process's peak memory.

Distributed training (``torchrun --nproc_per_node N``; gloo on CPU, NCCL on CUDA): every
rank draws the same global batch and rolls out its own strided shard of it. The loss is
normalised by the *global* number of active steps (one all-reduce of three scalars per
iteration) and gradients are summed across ranks, so an update is exactly the gradient
of the global-batch loss; BatchNorm running statistics are averaged after each update,
so replicas stay identical without wrapping the model in DistributedDataParallel (whose
hooks only cover ``forward``, while the agent is driven through ``encode``/``step``).
Evaluation is sharded the same way and gathered on rank 0, which alone writes files.

Resuming restores the weights, Adam's state, the batch sampler's position and every
rank's RNG state, so an interrupted run continues exactly as if it had not stopped.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from graph_sim import formats, metrics
from graph_sim.dataset import FEATURES_FILE, DatasetPaths, split_file
from graph_sim.env import BatchEnv, Observation
from graph_sim.features import FeatureSpec
from graph_sim.formats import InstructionEpisode, TrajectoryStep
from graph_sim.panorama import ORIENTATION_DIM, STOP
from graph_sim.synthetic.language import tokenize
from graph_sim.world import World
from selfmon_ros.agent.batching import collate_candidates, encode_instructions
from selfmon_ros.agent.checkpoint import Checkpoint, build_agent, restore_optimizer, save_checkpoint
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.model import ProjectionCache, SelfMonitoringAgent, loss_terms
from selfmon_ros.agent.vocab import EOS, Vocabulary

TRAIN_SPLIT = "train"
VALIDATION_SPLITS = ("val_seen", "val_unseen")
SELECTION_SPLIT = "val_unseen"  # best checkpoint by this split's SR, then SPL
FALLBACK_SELECTION_SPLIT = "val_seen"  # real R2R downloads may lack val_unseen
LAST_CHECKPOINT = "last.pt"
BEST_CHECKPOINT = "best.pt"
LOG_CSV = "log.csv"
LOG_JSONL = "log.jsonl"
DATA_FACTS = "data.json"  # what the run read: files, load times, language statistics
EVAL_BATCH_SIZE = 256  # no gradients at evaluation, so larger batches only amortise per-step overhead
LOGGED_METRICS = metrics.DEFAULT_TABLE_COLUMNS + ("episodes",)
RECORD_DECIMALS = 5  # attention weights and progress estimates in the per-step records


# --------------------------------------------------------------------------------------
# Data: world, features in memory, instruction episodes
# --------------------------------------------------------------------------------------


@dataclass
class NavigationData:
    """Everything a rollout needs, loaded once: graphs, features, instructions per split."""

    world: World
    features: dict[tuple[str, str], np.ndarray]
    splits: dict[str, list[InstructionEpisode]]
    feature_label: str  # the features file, or the computed source, for messages
    load_seconds: dict[str, float] = field(default_factory=dict)  # episodes, graphs, features

    @property
    def view_dim(self) -> int:
        return next(iter(self.features.values())).shape[1]

    def feature(self, scan: str, viewpoint: str) -> np.ndarray:
        try:
            return self.features[(scan, viewpoint)]
        except KeyError:
            raise KeyError(f"{self.feature_label}: no features for scan {scan!r}, viewpoint {viewpoint!r}") from None

    def env(self, max_steps: int) -> BatchEnv:
        return BatchEnv(self.world, self.feature, max_steps=max_steps)


SplitFiles = Mapping[str, Path | Sequence[Path]]  # split name -> one or more R2R episode files


def load_navigation_data(connectivity: Path, split_files: SplitFiles, features: FeatureSpec | Path) -> NavigationData:
    """Load the episode files (by split name) with the graphs and view features of their scans.

    ``features`` is a :class:`graph_sim.features.FeatureSpec` (a path means a TSV). Every
    panorama is decoded or computed once, here, so an environment step is a look-up.
    """
    spec = features if isinstance(features, FeatureSpec) else FeatureSpec("tsv", Path(features))
    files = {
        split: [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
        for split, paths in split_files.items()
    }
    spec.check()
    for path in (p for group in files.values() for p in group):
        if not path.is_file():
            raise FileNotFoundError(f"episode file not found: {path}")
    seconds: dict[str, float] = {}
    start = time.perf_counter()
    episodes = {split: formats.load_episodes_many(group) for split, group in files.items()}
    seconds["episodes"] = time.perf_counter() - start
    scans = {episode.scan for split in episodes.values() for episode in split}
    start = time.perf_counter()
    world = World.from_connectivity_dir(connectivity, sorted(scans))
    seconds["graphs"] = time.perf_counter() - start
    start = time.perf_counter()
    panoramas = spec.load(Path(connectivity), scans)
    seconds["features"] = time.perf_counter() - start
    missing = sorted({(scan, v) for scan in scans for v in world[scan].viewpoints} - panoramas.keys())
    if missing:  # fail at start-up, not at the first episode that walks there
        raise KeyError(f"{spec.label}: no features for {len(missing)} viewpoints of the graphs, e.g. {missing[0]}")
    return NavigationData(
        world, panoramas, {s: formats.expand_instructions(e) for s, e in episodes.items()}, spec.label, seconds
    )


def load_dataset_splits(dataset_dir: Path, splits: Sequence[str], feature_source: str | None = None) -> NavigationData:
    """The named splits of a dataset directory in the R2R layout (see :mod:`graph_sim.dataset`)."""
    dataset_dir = Path(dataset_dir)
    paths = DatasetPaths(dataset_dir / "connectivity", (), dataset_dir / FEATURES_FILE)
    return load_navigation_data(
        paths.connectivity, {s: split_file(dataset_dir, s) for s in splits}, paths.feature_spec(feature_source)
    )


@dataclass(frozen=True)
class TrainingData:
    """What a training run reads: graphs, training episodes, validation splits, features.

    Any R2R-format files by path; :meth:`from_dataset_dir` is the R2R layout's shorthand.
    ``select`` names the validation split that picks ``best.pt`` (SR, then SPL).
    """

    connectivity: Path
    train: tuple[Path, ...]
    validation: dict[str, tuple[Path, ...]]
    features: FeatureSpec
    select: str

    def __post_init__(self) -> None:
        if not self.train:
            raise ValueError("no training episode files given")
        if not self.validation:
            raise ValueError("no validation split given: training needs one to select checkpoints by")
        if self.select not in self.validation:
            raise ValueError(
                f"selection split {self.select!r} is not one of the validation splits {sorted(self.validation)}"
            )

    @classmethod
    def from_dataset_dir(
        cls, dataset_dir: Path, feature_source: str | None = None, select: str | None = None
    ) -> TrainingData:
        """``R2R_train.json`` for training, ``val_seen`` / ``val_unseen`` (those present) for validation."""
        dataset_dir = Path(dataset_dir)
        validation = {
            s: (split_file(dataset_dir, s),) for s in VALIDATION_SPLITS if split_file(dataset_dir, s).is_file()
        }
        paths = DatasetPaths(dataset_dir / "connectivity", (), dataset_dir / FEATURES_FILE)
        return cls(
            paths.connectivity,
            (split_file(dataset_dir, TRAIN_SPLIT),),
            validation,
            paths.feature_spec(feature_source),
            select or default_selection_split(validation),
        )

    def load(self) -> NavigationData:
        return load_navigation_data(self.connectivity, {TRAIN_SPLIT: self.train, **self.validation}, self.features)

    def describe(self) -> dict[str, Any]:
        """JSON-ready description, kept in the run directory's ``data.json``."""
        return {
            "connectivity": str(self.connectivity),
            "train": [str(p) for p in self.train],
            "validation": {k: [str(p) for p in v] for k, v in self.validation.items()},
            "feature_source": self.features.source,
            "features": None if self.features.path is None else str(self.features.path),
            "select": self.select,
        }


def language_report(vocab: Vocabulary, splits: Mapping[str, Sequence[InstructionEpisode]]) -> dict[str, dict[str, Any]]:
    """Per split: instruction lengths in tokens, how many were cut at ``max_words``, unknown-word rate.

    R2R instructions are free human text; this is what the tokenisation did to them.
    """
    report = {}
    for split, episodes in splits.items():
        tokens = [tokenize(e.instruction) for e in episodes]
        lengths = np.array([len(t) for t in tokens]) if tokens else np.zeros(1)
        cut = int(sum(len(t) > vocab.max_words - 1 for t in tokens))
        total = sum(len(t) for t in tokens)
        unknown = sum(w not in vocab for t in tokens for w in t)
        report[split] = {
            "instructions": len(episodes),
            "mean_tokens": float(lengths.mean()),
            "max_tokens": int(lengths.max()),
            "truncated": cut,
            "truncated_fraction": cut / max(len(episodes), 1),
            "unknown_token_fraction": unknown / max(total, 1),
        }
    return report


def check_feature_width(cfg: AgentConfig, data: NavigationData) -> None:
    """The config's candidate width must be the dataset's view width plus the orientation code."""
    width = data.view_dim + ORIENTATION_DIM
    if width != cfg.feature_dim:
        raise ValueError(
            f"{data.feature_label}: views have D = {data.view_dim}, so candidate features are {width} wide, "
            f"but the config has feature_dim = {cfg.feature_dim} (set feature_dim={width})"
        )


# --------------------------------------------------------------------------------------
# Batches
# --------------------------------------------------------------------------------------


class BatchSampler:
    """Epochs of shuffled instruction indices; the state is two integers, so resuming is exact."""

    def __init__(self, size: int, batch_size: int, seed: int) -> None:
        if size < 1:
            raise ValueError("cannot sample batches from an empty training split")
        self.size, self.batch_size, self.seed = size, batch_size, seed
        self.epoch, self.position = 0, 0

    def _order(self) -> np.ndarray:
        return np.random.default_rng([self.seed, self.epoch]).permutation(self.size)

    def next_batch(self) -> np.ndarray:
        """The next ``batch_size`` indices; an epoch boundary continues into a fresh shuffle."""
        taken: list[np.ndarray] = []
        needed = self.batch_size
        while needed:
            chunk = self._order()[self.position : self.position + needed]
            taken.append(chunk)
            needed -= len(chunk)
            self.position += len(chunk)
            if self.position == self.size:
                self.epoch, self.position = self.epoch + 1, 0
        return np.concatenate(taken)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "position": self.position}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        self.epoch, self.position = int(state["epoch"]), int(state["position"])


def shard(items: Sequence[Any], rank: int, world_size: int) -> list[Any]:
    """This rank's strided share of a global batch (every item on exactly one rank)."""
    return list(items[rank::world_size])


# --------------------------------------------------------------------------------------
# Distributed helpers (no-ops in a single process)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Distributed:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device_kind: str) -> Distributed:
    """Join the process group torchrun describes in the environment, if any."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return Distributed()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo", init_method="env://")
    return Distributed(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def resolve_device(name: str, ddp: Distributed) -> torch.device:
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} requested but torch finds no CUDA device")
        return torch.device("cuda", ddp.local_rank) if ddp.enabled else torch.device(name)
    if name != "cpu":
        raise ValueError(f"unknown device {name!r}; use 'cpu' or 'cuda'")
    return torch.device("cpu")


def sum_gradients(model: torch.nn.Module, ddp: Distributed) -> None:
    """All-reduce (sum) every gradient in one flat buffer; missing gradients count as zeros."""
    if not ddp.enabled:
        return
    params = list(model.parameters())
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params])
    dist.all_reduce(flat)
    offset = 0
    for p in params:
        count = p.numel()
        p.grad = flat[offset : offset + count].view_as(p).clone()
        offset += count


def average_buffers(model: torch.nn.Module, ddp: Distributed) -> None:
    """Average floating-point buffers (BatchNorm running statistics) across ranks."""
    if not ddp.enabled:
        return
    buffers = [b for b in model.buffers() if b.is_floating_point()]
    flat = torch.cat([b.reshape(-1) for b in buffers])
    dist.all_reduce(flat)
    flat /= ddp.world_size
    offset = 0
    for b in buffers:
        b.copy_(flat[offset : offset + b.numel()].view_as(b))
        offset += b.numel()


def broadcast_model(model: torch.nn.Module, ddp: Distributed) -> None:
    """Start every replica from rank 0's parameters and buffers."""
    if not ddp.enabled:
        return
    for tensor in list(model.parameters()) + list(model.buffers()):
        dist.broadcast(tensor.data, src=0)


def gather_dicts(part: dict, ddp: Distributed) -> dict | None:
    """Merge every rank's dictionary on rank 0 (other ranks get None)."""
    if not ddp.enabled:
        return part
    parts: list[dict] = [{} for _ in range(ddp.world_size)]
    dist.all_gather_object(parts, part)
    if not ddp.is_main:
        return None
    merged: dict = {}
    for p in parts:
        merged.update(p)
    return merged


# --------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------


@dataclass
class Stopwatch:
    """Seconds accumulated per phase ('env', 'batching', 'model')."""

    seconds: dict[str, float] = field(default_factory=lambda: {"env": 0.0, "batching": 0.0, "model": 0.0})

    @contextmanager
    def __call__(self, phase: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] += time.perf_counter() - start

    def reset(self) -> dict[str, float]:
        taken, self.seconds = self.seconds, {phase: 0.0 for phase in self.seconds}
        return taken


# --------------------------------------------------------------------------------------
# Rollouts
# --------------------------------------------------------------------------------------


def choose_actions(logits: torch.Tensor, teacher: torch.Tensor, feedback: str) -> torch.Tensor:
    """The next action per episode: sampled from the policy, the teacher's, or the argmax."""
    if feedback == "sample":
        return torch.distributions.Categorical(logits=logits).sample()
    if feedback == "teacher":
        return teacher
    if feedback == "argmax":
        return logits.argmax(dim=1)
    raise ValueError(f"unknown feedback {feedback!r}")


def _observation_targets(observations: Sequence[Observation], device: torch.device) -> tuple[torch.Tensor, ...]:
    teacher = torch.tensor([o.teacher_action for o in observations], dtype=torch.long, device=device)
    progress = torch.tensor([o.progress for o in observations], dtype=torch.float32, device=device)
    active = torch.tensor([not o.done for o in observations], dtype=torch.bool, device=device)
    return teacher, progress, active


def train_iteration(
    model: SelfMonitoringAgent,
    optimizer: torch.optim.Optimizer,
    env: BatchEnv,
    vocab: Vocabulary,
    cfg: AgentConfig,
    episodes: Sequence[InstructionEpisode],
    ddp: Distributed,
    watch: Stopwatch,
) -> dict[str, float]:
    """One rollout of this rank's episodes and one optimizer step; returns global-batch statistics."""
    device = next(model.parameters()).device
    model.train()
    with watch("env"):
        observations = env.reset(episodes)
    with watch("batching"):
        tokens, lengths, _ = encode_instructions(vocab, [e.instruction for e in episodes], cfg.max_words)
    with watch("model"):
        encoded = model.encode(tokens.to(device), lengths.to(device))
        state = model.initial_state(encoded)
    ce_sum = mse_sum = torch.zeros((), device=device)
    count = correct = torch.zeros((), device=device)
    for _ in range(cfg.max_steps):
        with watch("batching"):
            features, mask = collate_candidates(observations, cfg.feature_dim, cfg.use_vision)
            teacher, progress_target, active = _observation_targets(observations, device)
        with watch("model"):
            features, mask = features.to(device), mask.to(device)
            projected = model.project(features, mask)
            output = model.step(encoded, state, projected, mask)
            terms = loss_terms(output, teacher, progress_target, active)
            ce_sum, mse_sum, count = ce_sum + terms.cross_entropy, mse_sum + terms.progress_mse, count + terms.count
            with torch.no_grad():
                correct = correct + ((output.logits.argmax(dim=1) == teacher) & active).sum()
                chosen = choose_actions(output.logits, teacher, cfg.feedback)
            state = model.advance(output, projected, chosen)
        with watch("env"):
            observations = env.step(chosen.tolist())
        if env.done:
            break
    with watch("model"):
        totals = torch.stack([ce_sum.detach(), mse_sum.detach(), count, correct.to(count.dtype)])
        if ddp.enabled:
            dist.all_reduce(totals)
        global_count = totals[2].clamp_min(1.0)
        ce_weight = cfg.loss_lambda if model.has_progress_monitor else 1.0
        loss = (ce_weight * ce_sum + (1.0 - ce_weight) * mse_sum) / global_count
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        sum_gradients(model, ddp)
        optimizer.step()
        average_buffers(model, ddp)
    ce, mse, accuracy = (totals[[0, 1, 3]] / global_count).tolist()
    return {
        "loss": ce_weight * ce + (1.0 - ce_weight) * mse,
        "cross_entropy": ce,
        "progress_mse": mse,
        "teacher_accuracy": accuracy,  # argmax == teacher action, over active steps
        "steps_per_episode": float(totals[2]) / cfg.batch_size,  # decisions per episode of the global batch
    }


def _round(values: torch.Tensor) -> list[float]:
    return [round(float(v), RECORD_DECIMALS) for v in values]


def _step_records(
    observations: Sequence[Observation],
    output: Any,
    chosen: torch.Tensor,
    token_texts: Sequence[list[str]],
    batch_rows: Sequence[int],
) -> list[dict[str, Any]]:
    """One JSON-ready record per still-running episode of one greedy step."""
    probabilities = torch.softmax(output.logits, dim=1).cpu()
    text_attention = output.text_attention.cpu()
    visual_attention = output.visual_attention.cpu()
    progress = None if output.progress is None else output.progress.cpu()
    records = []
    for b in batch_rows:
        obs, action, actions = observations[b], int(chosen[b]), observations[b].action_count
        words = token_texts[b]
        records.append(
            {
                "instr_id": obs.instr_id,
                "step": obs.step,
                "viewpoint": obs.viewpoint,
                "heading": obs.heading,
                "candidates": [c.viewpoint for c in obs.candidates],
                "action": action,
                "action_viewpoint": "STOP" if action == STOP else obs.candidates[action - 1].viewpoint,
                "teacher_action": obs.teacher_action,
                "probabilities": _round(probabilities[b, :actions]),
                "visual_attention": _round(visual_attention[b, :actions]),
                "tokens": words,
                "text_attention": _round(text_attention[b, : len(words)]),
                "progress": None if progress is None else round(float(progress[b]), RECORD_DECIMALS),
                "progress_target": obs.progress,
                "distance_to_goal": obs.distance_to_goal,
            }
        )
    return records


def _attended_tokens(text: str, max_words: int) -> list[str]:
    """The tokens textual attention runs over, as :meth:`Vocabulary.encode` keeps them."""
    return tokenize(text)[: max_words - 1] + [EOS]


@torch.no_grad()
def greedy_decode(
    model: SelfMonitoringAgent,
    env: BatchEnv,
    vocab: Vocabulary,
    cfg: AgentConfig,
    episodes: Sequence[InstructionEpisode],
    batch_size: int = EVAL_BATCH_SIZE,
    record: Callable[[list[dict[str, Any]]], None] | None = None,
) -> dict[str, list[TrajectoryStep]]:
    """Argmax-decode every episode in batches; trajectories by instruction id.

    ``record``, if given, receives the per-step records (chosen action, action
    probabilities, textual and visual attention, progress estimate and target) of each step.
    """
    device = next(model.parameters()).device
    model.eval()
    cache = ProjectionCache(model)  # g(v) and its weight products once per (viewpoint, heading)
    trajectories: dict[str, list[TrajectoryStep]] = {}
    for start in range(0, len(episodes), batch_size):
        batch = episodes[start : start + batch_size]
        observations = env.reset(batch)
        tokens, lengths, _ = encode_instructions(vocab, [e.instruction for e in batch], cfg.max_words)
        encoded = model.encode(tokens.to(device), lengths.to(device))
        state = model.initial_state(encoded)
        words = [_attended_tokens(e.instruction, cfg.max_words) for e in batch] if record else []
        for _ in range(cfg.max_steps):
            features, mask = collate_candidates(observations, cfg.feature_dim, cfg.use_vision)
            features, mask = features.to(device), mask.to(device)
            keys = [(o.scan, o.viewpoint, o.heading) for o in observations]
            table = cache.lookup(keys, features, mask)
            output = model.step(encoded, state, table, mask)
            chosen = output.logits.argmax(dim=1)
            state = model.advance(output, table, chosen)
            if record is not None:
                running = [b for b, o in enumerate(observations) if not o.done]
                record(_step_records(observations, output, chosen.cpu(), words, running))
            observations = env.step(chosen.tolist())
            if env.done:
                break
        trajectories.update(env.trajectories())
    return trajectories


def score(data: NavigationData, split: str, trajectories: Mapping[str, Sequence[TrajectoryStep]]) -> dict[str, float]:
    """Aggregate graph_sim metrics of a split's trajectories (every instruction must be there)."""
    items = {e.instr_id: e for e in data.splits[split]}
    per_episode = metrics.evaluate_trajectories(
        {k: [step[0] for step in t] for k, t in trajectories.items()},
        {k: e.path for k, e in items.items()},
        data.world.distance_fn,
        {k: e.scan for k, e in items.items()},
    )
    return metrics.aggregate(list(per_episode.values()))


def evaluate_splits(
    model: SelfMonitoringAgent,
    data: NavigationData,
    vocab: Vocabulary,
    cfg: AgentConfig,
    splits: Sequence[str],
    ddp: Distributed,
) -> dict[str, dict[str, float]] | None:
    """Greedy metrics per split; sharded across ranks, aggregated on rank 0 (None elsewhere)."""
    env = data.env(cfg.max_steps)
    results: dict[str, dict[str, float]] = {}
    for split in splits:
        part = greedy_decode(model, env, vocab, cfg, shard(data.splits[split], ddp.rank, ddp.world_size))
        trajectories = gather_dicts(part, ddp)
        if trajectories is not None:
            results[split] = score(data, split, trajectories)
    return results if ddp.is_main else None


# --------------------------------------------------------------------------------------
# Best checkpoint, logs
# --------------------------------------------------------------------------------------


def selection_key(result: Mapping[str, float]) -> tuple[float, float]:
    """What "better" means for checkpoint selection: success rate, then SPL."""
    return (float(result["success"]), float(result["spl"]))


def is_better(candidate: Mapping[str, float], best: Mapping[str, float] | None) -> bool:
    """Strictly better SR, or equal SR and strictly better SPL; the first of equals is kept."""
    return best is None or not best or selection_key(candidate) > selection_key(best)


def default_selection_split(splits: Sequence[str]) -> str:
    """val_unseen, else val_seen, else the only validation split there is."""
    if SELECTION_SPLIT in splits:
        return SELECTION_SPLIT
    if FALLBACK_SELECTION_SPLIT in splits:
        return FALLBACK_SELECTION_SPLIT
    if len(splits) == 1:
        return next(iter(splits))
    raise ValueError(
        f"no validation split to select checkpoints by: need {SELECTION_SPLIT} or {FALLBACK_SELECTION_SPLIT}, "
        f"or name one (select); have {sorted(splits)}"
    )


def peak_memory_mb() -> float:
    """This process's peak resident memory so far (Linux reports kilobytes)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def csv_columns(splits: Sequence[str]) -> list[str]:
    train_columns = [
        "iteration",
        "elapsed_s",
        "iterations_per_s",
        "loss",
        "cross_entropy",
        "progress_mse",
        "teacher_accuracy",
        "steps_per_episode",
        "env_s",
        "batching_s",
        "model_s",
        "eval_s",
        "max_rss_mb",
        "best",
    ]
    return train_columns + [f"{split}_{name}" for split in splits for name in LOGGED_METRICS]


def append_logs(out_dir: Path, row: dict[str, Any], splits: Sequence[str]) -> None:
    """One line in log.jsonl (nested) and one row in log.csv (flat; header on first write)."""
    with open(out_dir / LOG_JSONL, "a", encoding="utf-8") as stream:
        stream.write(json.dumps(row) + "\n")
    flat = {key: value for key, value in row.items() if not isinstance(value, dict)}
    flat.update({k: row["train"][k] for k in row["train"]})
    for split in splits:
        flat.update({f"{split}_{name}": row[split][name] for name in LOGGED_METRICS})
    path = out_dir / LOG_CSV
    new = not path.is_file() or path.stat().st_size == 0
    with open(path, "a", encoding="utf-8", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=csv_columns(splits))
        if new:
            writer.writeheader()
        writer.writerow(flat)


# --------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    model: SelfMonitoringAgent
    iteration: int
    best: dict[str, Any]
    history: list[dict[str, Any]]  # the rows written to the logs (rank 0; empty elsewhere)
    losses: list[float]  # training loss of every iteration run in this call


def _rng_states(device: torch.device) -> dict[str, torch.Tensor]:
    states = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        states["cuda"] = torch.cuda.get_rng_state(device)
    return states


def _set_rng_states(states: Mapping[str, torch.Tensor], device: torch.device) -> None:
    torch.set_rng_state(states["torch"])
    if device.type == "cuda" and "cuda" in states:
        torch.cuda.set_rng_state(states["cuda"], device)


def _all_rng_states(device: torch.device, ddp: Distributed) -> list[dict[str, torch.Tensor]]:
    mine = {k: v.cpu() for k, v in _rng_states(device).items()}
    if not ddp.enabled:
        return [mine]
    everyone: list[dict[str, torch.Tensor]] = [{} for _ in range(ddp.world_size)]
    dist.all_gather_object(everyone, mine)
    return everyone


def train(
    cfg: AgentConfig,
    dataset: TrainingData | Path,
    out_dir: Path,
    resume: Checkpoint | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train to ``cfg.iterations`` (from ``resume``'s iteration if given), writing into ``out_dir``.

    ``dataset`` is a :class:`TrainingData` or a dataset directory in the R2R layout (read
    with ``cfg.view_features``). The config saved with the checkpoints records the feature
    source actually used.
    """
    ddp = init_distributed(cfg.device.split(":")[0])
    device = resolve_device(cfg.device, ddp)
    if ddp.enabled and device.type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", ddp.world_size))))
    if cfg.batch_size < ddp.world_size:
        raise ValueError(f"batch_size {cfg.batch_size} is smaller than the {ddp.world_size} ranks sharing it")
    out_dir = Path(out_dir)
    if resume is None and any((out_dir / name).exists() for name in (LAST_CHECKPOINT, LOG_JSONL, LOG_CSV)):
        raise ValueError(f"{out_dir} already holds a training run; resume it or choose another output directory")
    if ddp.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)

    spec = dataset if isinstance(dataset, TrainingData) else TrainingData.from_dataset_dir(dataset, cfg.view_features)
    if cfg.view_features != spec.features.source:
        cfg = cfg.replace(view_features=spec.features.source)
    load_start = time.perf_counter()
    data = spec.load()
    check_feature_width(cfg, data)
    load_seconds = time.perf_counter() - load_start
    available = list(spec.validation)
    select_by = spec.select
    train_items = data.splits[TRAIN_SPLIT]

    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    if resume is None:
        vocab = Vocabulary.build((e.instruction for e in train_items), cfg.min_word_count, cfg.max_words)
        model = SelfMonitoringAgent(cfg, len(vocab)).to(device)
    else:
        vocab = resume.vocab
        model = build_agent(dataclasses.replace(resume, config=cfg), device)  # cfg may extend iterations
    broadcast_model(model, ddp)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sampler = BatchSampler(len(train_items), cfg.batch_size, cfg.seed)
    torch.manual_seed(cfg.seed + 1 + ddp.rank)  # dropout and action sampling differ per rank
    iteration, best = 0, {}
    if resume is not None:
        restore_optimizer(resume, optimizer)
        for group in optimizer.param_groups:  # the config may lower or raise lr on resume
            group["lr"] = cfg.lr
        iteration, best = resume.iteration, dict(resume.best)
        state = resume.train_state
        if "sampler" in state:
            sampler.load_state_dict(state["sampler"])
        rng = state.get("rng", [])
        if len(rng) == ddp.world_size:
            _set_rng_states(rng[ddp.rank], device)
        else:  # a different number of ranks: fresh, still deterministic, streams
            torch.manual_seed(cfg.seed + 1 + ddp.rank + iteration)

    feature_mb = sum(a.nbytes for a in data.features.values()) / 2**20
    language = language_report(vocab, data.splits)
    if ddp.is_main:
        facts = {
            "data": spec.describe(),
            "load_seconds": {**data.load_seconds, "total": load_seconds},
            "panoramas": len(data.features),
            "feature_mb": feature_mb,
            "view_dim": data.view_dim,
            "vocabulary": len(vocab),
            "min_word_count": cfg.min_word_count,
            "max_words": cfg.max_words,
            "language": language,
            "parameters": sum(p.numel() for p in model.parameters()),
        }
        (out_dir / DATA_FACTS).write_text(json.dumps(facts, indent=1) + "\n")
    if ddp.is_main and progress:
        phases = ", ".join(f"{k} {v:.1f} s" for k, v in data.load_seconds.items())
        print(
            f"loaded {', '.join(f'{len(v)} {k}' for k, v in data.splits.items())} instructions and "
            f"{len(data.features)} panoramas ({spec.features.source}, D = {data.view_dim}, {feature_mb:.0f} MB "
            f"in memory) in {load_seconds:.1f} s ({phases}); vocabulary {len(vocab)} words "
            f"(min count {cfg.min_word_count}); {sum(p.numel() for p in model.parameters())} parameters; "
            f"{ddp.world_size} rank(s) on {device}"
        )
        for split, facts_of in language.items():
            print(
                f"  {split}: {facts_of['instructions']} instructions, {facts_of['mean_tokens']:.1f} tokens on average "
                f"(max {facts_of['max_tokens']}), {facts_of['truncated']} cut at {cfg.max_words} "
                f"({100 * facts_of['truncated_fraction']:.1f}%), {100 * facts_of['unknown_token_fraction']:.2f}% "
                f"tokens <unk>"
            )
    env = data.env(cfg.max_steps)
    watch = Stopwatch()
    history: list[dict[str, Any]] = []
    losses: list[float] = []
    window: list[dict[str, float]] = []
    start_time = window_start = time.perf_counter()
    bar = tqdm(
        total=cfg.iterations,
        initial=iteration,
        desc="train",
        unit="it",
        disable=not (progress and ddp.is_main),
        dynamic_ncols=True,
    )
    while iteration < cfg.iterations:
        batch = [train_items[i] for i in sampler.next_batch()]
        stats = train_iteration(model, optimizer, env, vocab, cfg, shard(batch, ddp.rank, ddp.world_size), ddp, watch)
        iteration += 1
        losses.append(stats["loss"])
        window.append(stats)
        bar.update(1)
        bar.set_postfix(loss=f"{stats['loss']:.3f}", refresh=False)
        if iteration % cfg.eval_every and iteration != cfg.iterations:
            continue
        # -- evaluate, log, checkpoint --------------------------------------------------
        train_seconds = time.perf_counter() - window_start
        phases = watch.reset()
        eval_start = time.perf_counter()
        results = evaluate_splits(model, data, vocab, cfg, available, ddp)
        eval_seconds = time.perf_counter() - eval_start
        rng_states = _all_rng_states(device, ddp)
        if ddp.is_main:
            assert results is not None
            improved = is_better(results[select_by], best.get("metrics"))
            if improved:
                best = {"iteration": iteration, "split": select_by, "metrics": results[select_by]}
            row = {
                "iteration": iteration,
                "elapsed_s": round(time.perf_counter() - start_time, 3),
                "iterations_per_s": len(window) / train_seconds,
                "eval_s": eval_seconds,
                "max_rss_mb": peak_memory_mb(),
                "best": improved,
                "train": {
                    **{k: float(np.mean([w[k] for w in window])) for k in window[0]},
                    **{f"{phase}_s": seconds / len(window) for phase, seconds in phases.items()},
                },
                **results,
            }
            train_state = {"sampler": sampler.state_dict(), "rng": rng_states}
            save_checkpoint(out_dir / LAST_CHECKPOINT, cfg, vocab, model, iteration, optimizer, best, train_state)
            if improved:
                save_checkpoint(out_dir / BEST_CHECKPOINT, cfg, vocab, model, iteration, optimizer, best, train_state)
            append_logs(out_dir, row, available)
            history.append(row)
            table = metrics.format_table({s: results[s] for s in available}, LOGGED_METRICS, f"it {iteration}")
            bar.write(
                f"iteration {iteration}: loss {row['train']['loss']:.4f}, {row['iterations_per_s']:.2f} it/s "
                f"(per it: env {row['train']['env_s']:.3f} s, batching {row['train']['batching_s']:.3f} s, "
                f"model {row['train']['model_s']:.3f} s), eval {eval_seconds:.1f} s\n{table}"
            )
        if ddp.enabled:
            dist.barrier()
        window, window_start = [], time.perf_counter()
    bar.close()
    return TrainResult(model, iteration, best, history, losses)
