"""Training the self-monitoring agent: one plain loop, top to bottom.

Each iteration rolls a batch of training instructions out in :class:`graph_sim.env.BatchEnv`
on the host, or with the world on the model's device in
:class:`~selfmon_ros.agent.device_env.DeviceEnv` (the default on a GPU), actions from
``feedback``, and takes one Adam step on the paper's loss
``lambda * CE + (1 - lambda) * MSE(progress)`` (CE alone without a progress monitor), both
terms averaged over the (episode, step) pairs before each episode ended. Every
``eval_every`` iterations (and at the end) it decodes the validation splits greedily,
appends a row to the logs (:mod:`selfmon_ros.agent.runlog`), writes ``last.pt`` and, if the
selection split's SR (ties: SPL) is the best so far, ``best.pt``.

Under ``torchrun`` (:mod:`selfmon_ros.agent.distributed`) the loss is normalised by the
*global* number of active steps, so an update is exactly the gradient of the global-batch
loss; evaluation is sharded and gathered on rank 0, which alone writes files. Resuming
restores weights, Adam's state, the sampler's position and every rank's RNG state, so a
run continues exactly as if it had not stopped.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from graph_sim import metrics
from graph_sim.env import BatchEnv, Observation
from graph_sim.formats import InstructionEpisode
from selfmon_ros.agent.batching import StepInputs, collate_candidates, encode_instructions
from selfmon_ros.agent.checkpoint import Checkpoint, build_agent, restore_optimizer, save_checkpoint
from selfmon_ros.agent.config import FLOAT32, AgentConfig
from selfmon_ros.agent.data import TRAIN_SPLIT, NavigationData, TrainingData, check_feature_width, language_report
from selfmon_ros.agent.decoding import GREEDY
from selfmon_ros.agent.device_env import DeviceEnv
from selfmon_ros.agent.device_greedy import DeviceWorld
from selfmon_ros.agent.distributed import (
    Distributed,
    all_rng_states,
    average_buffers,
    broadcast_model,
    gather_dicts,
    init_distributed,
    resolve_device,
    set_rng_states,
    shard,
    sum_gradients,
)
from selfmon_ros.agent.inference import run_inference
from selfmon_ros.agent.model import SelfMonitoringAgent, loss_terms
from selfmon_ros.agent.runlog import LOG_CSV, LOG_JSONL, LOGGED_METRICS, Stopwatch, append_logs, peak_memory_mb
from selfmon_ros.agent.vocab import Vocabulary

LAST_CHECKPOINT = "last.pt"
BEST_CHECKPOINT = "best.pt"
DATA_FACTS = "data.json"  # what the run read: files, load times, language statistics
EVAL_BATCH_SIZE = 256  # no gradients at evaluation, so larger batches only amortise per-step overhead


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


def choose_actions(logits: torch.Tensor, teacher: torch.Tensor, feedback: str) -> torch.Tensor:
    """The next action per episode: sampled from the policy, the teacher's, or the argmax."""
    if feedback == "sample":
        # What torch.multinomial does for one sample (the same draws), minus its checks of the
        # probabilities, which read them back: argmax of p / q with q ~ Exp(1).
        # A masked action (p = 0) scores -1, never NaN, even were a draw exactly 0.
        probs = torch.softmax(logits, dim=1)
        return torch.where(probs > 0, probs / torch.empty_like(probs).exponential_(1), -1.0).argmax(dim=1)
    if feedback == "teacher":
        return teacher
    if feedback == "argmax":
        return logits.argmax(dim=1)
    raise ValueError(f"unknown feedback {feedback!r}")


def _step_inputs(observations: Sequence[Observation], cfg: AgentConfig) -> StepInputs:
    """One step's host tensors; a teacher action on padding is refused here, not read back from the loss."""
    features, mask = collate_candidates(observations, cfg.feature_dim, cfg.use_vision)
    teacher = torch.tensor([o.teacher_action for o in observations], dtype=torch.long)
    progress = torch.tensor([o.progress for o in observations], dtype=torch.float32)
    active = torch.tensor([not o.done for o in observations], dtype=torch.bool)
    padded = active & (teacher >= mask.sum(dim=1))
    if bool(padded.any()):
        o = observations[int(padded.nonzero()[0])]
        raise ValueError(f"episode {o.instr_id} at {o.viewpoint}: teacher action {o.teacher_action} is padding")
    return StepInputs(features, mask, mask.flatten().nonzero().squeeze(1), teacher, progress, active)


def _to_device(inputs: StepInputs, device: torch.device) -> StepInputs:
    """``inputs`` on ``device``; to a GPU from pinned memory, so the copy does not wait for the GPU."""
    if device.type != "cuda":
        return StepInputs(*(t.to(device) for t in inputs))
    return StepInputs(*(t.pin_memory().to(device, non_blocking=True) for t in inputs))


class HostRollout:
    """A training batch stepped by :class:`BatchEnv` on the host.

    Each step's tensors go to ``device``, and the actions taken come back (with teacher
    forcing they are the host's own teacher tensor). :class:`~selfmon_ros.agent.device_env.DeviceEnv`
    is the same interface with the world on the device.
    """

    def __init__(self, env: BatchEnv, cfg: AgentConfig, device: torch.device) -> None:
        self.env, self.cfg, self.device = env, cfg, device

    def reset(self, episodes: Sequence[InstructionEpisode]) -> None:
        self._observations = self.env.reset(episodes)

    def inputs(self) -> StepInputs:
        self._host = _step_inputs(self._observations, self.cfg)
        return _to_device(self._host, self.device)

    def project(self, model: SelfMonitoringAgent, inputs: StepInputs) -> torch.Tensor:
        return model.project(inputs.features, inputs.mask, inputs.real_rows)

    def step(self, chosen: torch.Tensor) -> None:
        taken = self._host.teacher if self.cfg.feedback == "teacher" else chosen
        self._observations = self.env.step(taken.tolist())

    @property
    def done(self) -> bool:
        return self.env.done


Rollout = HostRollout | DeviceEnv


def train_iteration(
    model: SelfMonitoringAgent,
    optimizer: torch.optim.Optimizer,
    env: Rollout,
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
        env.reset(episodes)
    with watch("batching"):
        tokens, lengths, _ = encode_instructions(vocab, [e.instruction for e in episodes], cfg.max_words)
    with watch("model"):
        encoded = model.encode(tokens.to(device), lengths)  # lengths stay on the host, where packing reads them
        state = model.initial_state(encoded)
    ce_sum = mse_sum = torch.zeros((), device=device)
    count = correct = torch.zeros((), device=device)
    for _ in range(cfg.max_steps):
        # On a GPU the step reads nothing back but, from the host's numpy environment, the actions
        # it takes (none with teacher forcing); from a DeviceEnv nothing.
        with watch("batching"):
            inputs = env.inputs()
            features, mask, _, teacher, progress_target, active = inputs
        with watch("model"):
            projected = env.project(model, inputs)
            output = model.step(encoded, state, projected, mask)
            terms = loss_terms(output, teacher, progress_target, active, check_targets=False)
            ce_sum, mse_sum, count = ce_sum + terms.cross_entropy, mse_sum + terms.progress_mse, count + terms.count
            with torch.no_grad():
                correct = correct + ((output.logits.argmax(dim=1) == teacher) & active).sum()
                chosen = choose_actions(output.logits, teacher, cfg.feedback)
            state = model.advance(output, projected, chosen)
        with watch("env"):
            env.step(chosen)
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


def evaluate_splits(
    model: SelfMonitoringAgent,
    data: NavigationData,
    vocab: Vocabulary,
    cfg: AgentConfig,
    splits: Sequence[str],
    ddp: Distributed,
) -> dict[str, dict[str, float]] | None:
    """Greedy metrics per split; sharded across ranks, aggregated on rank 0 (None elsewhere)."""
    results: dict[str, dict[str, float]] = {}
    exact = cfg.replace(weight_precision=FLOAT32)  # checkpoints are selected on the weights they store
    for split in splits:
        episodes = shard(data.splits[split], ddp.rank, ddp.world_size)
        decoded = run_inference(model, vocab, data.world, data.feature, episodes, GREEDY, exact, EVAL_BATCH_SIZE)
        trajectories = gather_dicts(decoded.final_trajectories(), ddp)
        if trajectories is not None:
            results[split] = data.score(split, trajectories)
    return results if ddp.is_main else None


def selection_key(result: Mapping[str, float]) -> tuple[float, float]:
    """What "better" means for checkpoint selection: success rate, then SPL."""
    return (float(result["success"]), float(result["spl"]))


def is_better(candidate: Mapping[str, float], best: Mapping[str, float] | None) -> bool:
    """Strictly better SR, or equal SR and strictly better SPL; the first of equals is kept."""
    return best is None or not best or selection_key(candidate) > selection_key(best)


@dataclass
class TrainResult:
    model: SelfMonitoringAgent
    iteration: int
    best: dict[str, Any]
    history: list[dict[str, Any]]  # the rows written to the logs (rank 0; empty elsewhere)
    losses: list[float]  # training loss of every iteration run in this call


def train(
    cfg: AgentConfig,
    dataset: TrainingData | Path,
    out_dir: Path,
    resume: Checkpoint | None = None,
    progress: bool = True,
    on_device: bool | None = None,
) -> TrainResult:
    """Train to ``cfg.iterations`` (from ``resume``'s iteration if given), writing into ``out_dir``.

    ``dataset`` is a :class:`TrainingData` or a dataset directory in the R2R layout (read
    with ``cfg.view_features``). The config saved with the checkpoints records the feature
    source actually used. ``on_device`` rolls the batches out in a
    :class:`~selfmon_ros.agent.device_env.DeviceEnv` (default: on a GPU), otherwise in the
    host's :class:`BatchEnv`.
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
            set_rng_states(rng[ddp.rank], device)
        else:  # a different number of ranks: fresh, still deterministic, streams
            torch.manual_seed(cfg.seed + 1 + ddp.rank + iteration)

    on_device_env = device.type == "cuda" if on_device is None else on_device
    if on_device_env:
        world = DeviceWorld(data.world, data.feature, data.view_dim, device, cfg.use_vision)
        env: Rollout = DeviceEnv(world, cfg.max_steps, cfg.progress_radius)
    else:
        env = HostRollout(data.env(cfg.max_steps, cfg.progress_radius), cfg, device)
    feature_mb = sum(a.nbytes for a in data.features.values()) / 2**20
    parameters = sum(p.numel() for p in model.parameters())
    show = progress and ddp.is_main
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
            "parameters": parameters,
        }
        (out_dir / DATA_FACTS).write_text(json.dumps(facts, indent=1) + "\n")
    if show:
        phases = ", ".join(f"{k} {v:.1f} s" for k, v in data.load_seconds.items())
        print(
            f"loaded {', '.join(f'{len(v)} {k}' for k, v in data.splits.items())} instructions and "
            f"{len(data.features)} panoramas ({spec.features.source}, D = {data.view_dim}, {feature_mb:.0f} MB "
            f"in memory) in {load_seconds:.1f} s ({phases}); vocabulary {len(vocab)} words "
            f"(min count {cfg.min_word_count}); {parameters} parameters; "
            f"{ddp.world_size} rank(s) on {device}, rollouts on the {'device' if on_device_env else 'host'}"
        )
        for split, facts_of in language.items():
            print(
                f"  {split}: {facts_of['instructions']} instructions, {facts_of['mean_tokens']:.1f} tokens on average "
                f"(max {facts_of['max_tokens']}), {facts_of['truncated']} cut at {cfg.max_words} "
                f"({100 * facts_of['truncated_fraction']:.1f}%), {100 * facts_of['unknown_token_fraction']:.2f}% "
                f"tokens <unk>"
            )
    watch = Stopwatch()
    history: list[dict[str, Any]] = []
    losses: list[float] = []
    window: list[dict[str, float]] = []
    start_time = window_start = time.perf_counter()
    bar = tqdm(total=cfg.iterations, initial=iteration, desc="train", unit="it", disable=not show, dynamic_ncols=True)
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
        rng_states = all_rng_states(device, ddp)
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
