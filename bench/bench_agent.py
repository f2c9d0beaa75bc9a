#!/usr/bin/env python3
"""Benchmark the agent model at the ``paper`` preset on CPU against a naive reference.

Two measurements, each next to ``NaiveAgent``, a straightforward implementation of the
same equations on the same weights, written here: packed ``nn.LSTM`` encoder; g(v) by
the plain module chain over the whole padded candidate tensor at every step (batch-norm
statistics from the real rows, so the numbers match the model's); masks built by Python
loops over rows; positional codes re-added every step; one module call per equation.

* inference, batch 1, eval mode: ms per decoder step. The model's step uses the
  per-viewpoint :class:`ProjectionCache` (g(v) and its products with the decoder's
  weights computed once per viewpoint, then reused by every step/beam at it) and an
  instruction folded once per episode. What those caches cost to fill, the unfolded
  step, and whole greedy episodes over new viewpoints (cold cache, so every viewpoint
  pays g(v) once) are reported too, so the step number is not read alone.
* training, batch 64, 10 steps, forward + backward (no optimizer step): ms per episode.

Candidate counts come from random walks on the synthetic world's graph (the default
dataset, generated into a temporary directory when absent), so padding is realistic;
features and tokens are random (the paper's 2048-d ResNet views are not in the
synthetic data). Before timing, both implementations are checked to agree (eval outputs;
training loss and gradients with dropout off). Timings are best-of-N with the median
alongside, model and reference interleaved round by round, because the machine may be
shared.

    .venv/bin/python bench/bench_agent.py [--threads 1 2] [--repeats 7] [--batch 64] [--steps 10] [--device cuda]

On a GPU (``--device cuda``) both run there, every timing waits for the device to finish,
and the float16 / int8 weights (CPU kernels) are left out. The model's training row then
takes g(v) over the padded width (``project_padded``, what a DeviceEnv rollout runs), and
its masks are on the device beforehand: no step waits for the GPU.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from graph_sim import formats  # noqa: E402
from graph_sim.dataset import default_dataset_dir, split_file  # noqa: E402
from graph_sim.env import BatchEnv  # noqa: E402
from graph_sim.panorama import N_VIEWS  # noqa: E402
from graph_sim.synthetic.generate import SyntheticConfig, generate  # noqa: E402
from graph_sim.world import World  # noqa: E402
from selfmon_ros.agent import folded  # noqa: E402
from selfmon_ros.agent.config import FLOAT32, WEIGHT_PRECISIONS, AgentConfig  # noqa: E402
from selfmon_ros.agent.folded import ProjectionCache  # noqa: E402
from selfmon_ros.agent.model import (  # noqa: E402
    CandidateTable,
    DecoderState,
    SelfMonitoringAgent,
    StepOutput,
    combine_losses,
    loss_terms,
    positional_encoding,
)

VOCAB_SIZE = 1000  # about R2R's training vocabulary at min count 5
INSTRUCTION_WORDS = (20, 60)  # token-length range of the random instructions (R2R mean ~29 words)


# ---------------------------------------------------------------------------- the naive reference


class NaiveAgent:
    """The model's equations written the straightforward way, on the model's own weights."""

    def __init__(self, model: SelfMonitoringAgent) -> None:
        self.m = model
        self.cfg = model.cfg

    def encode(self, tokens: torch.Tensor, lengths: list[int]):
        m = self.m
        mask = torch.zeros(tokens.shape, dtype=torch.bool, device=tokens.device)
        for b, n in enumerate(lengths):
            mask[b, :n] = True
        embedded = m.encoder_dropout(m.embedding(tokens))
        packed = torch.nn.utils.rnn.pack_padded_sequence(
            embedded, torch.tensor(lengths), batch_first=True, enforce_sorted=False
        )
        out, (h_n, c_n) = m.encoder(packed)
        context, _ = torch.nn.utils.rnn.pad_packed_sequence(out, batch_first=True, total_length=tokens.shape[1])
        return context, mask, torch.tanh(m.init_state(h_n[-1])), c_n[-1]

    def project(self, features: torch.Tensor, counts: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """g(v) over the whole padded tensor; batch-norm statistics from the real rows only."""
        bn_in, fc, bn_out, dropout, relu = self.m.project_features
        mask = torch.zeros(features.shape[:2], dtype=torch.bool, device=features.device)
        for b, n in enumerate(counts):
            mask[b, :n] = True
        x = self.naive_batch_norm(bn_in, features, mask)
        y = self.naive_batch_norm(bn_out, fc(x), mask)
        return relu(dropout(y)) * mask.unsqueeze(2), mask

    def naive_batch_norm(self, bn: torch.nn.BatchNorm1d, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if self.m.training:
            real = x[mask]
            mean = real.mean(0)
            var = ((real - mean) ** 2).mean(0)  # not Tensor.var: its column reduction is ~10x slower on CPU
        else:
            mean, var = bn.running_mean, bn.running_var
        return (x - mean) / torch.sqrt(var + bn.eps) * bn.weight + bn.bias

    def step(self, context, words_mask, h, c, prev_action, projected, counts: list[int]):
        m, cfg = self.m, self.cfg
        action_mask = torch.zeros(projected.shape[:2], dtype=torch.bool, device=projected.device)
        visual_mask = torch.zeros(projected.shape[:2], dtype=torch.bool, device=projected.device)
        for b, n in enumerate(counts):
            action_mask[b, :n] = True
            visual_mask[b, 1:n] = True
        # textual attention over PE(x)
        keys = context + positional_encoding(context.shape[1], cfg.hidden).to(context.device)
        scores = torch.bmm(keys, m.text_query(h).unsqueeze(2)).squeeze(2)
        alpha = torch.softmax(scores.masked_fill(~words_mask, -math.inf), dim=1)
        text = torch.bmm(alpha.unsqueeze(1), context).squeeze(1)
        # visual attention over navigable candidates
        visual_scores = torch.bmm(projected, m.visual_query(h).unsqueeze(2)).squeeze(2)
        beta = torch.softmax(visual_scores.masked_fill(~visual_mask, -math.inf), dim=1)
        beta = torch.where(visual_mask.any(1, keepdim=True), beta, torch.zeros_like(beta))
        visual = torch.bmm(beta.unsqueeze(1), projected).squeeze(1)
        h_new, c_new = m.decoder_cell(torch.cat([text, visual, prev_action], 1), (h, c))
        logits = torch.bmm(projected, m.action_query(torch.cat([h_new, text], 1)).unsqueeze(2)).squeeze(2)
        logits = logits.clone()
        for b, n in enumerate(counts):
            logits[b, n:] = -math.inf
        h_pm = torch.sigmoid(m.progress_gate(torch.cat([h, visual], 1))) * torch.tanh(c_new)
        padded_alpha = torch.cat([alpha, alpha.new_zeros(alpha.shape[0], cfg.max_words - alpha.shape[1])], 1)
        progress = torch.tanh(m.progress_head(torch.cat([padded_alpha, h_pm], 1))).squeeze(1)
        return logits, progress, h_new, c_new


# ---------------------------------------------------------------------------- workloads


def candidate_counts(root: Path, batch: int, steps: int, seed: int) -> np.ndarray:
    """(steps, batch) action counts (STOP + candidates) along random walks on the graph."""
    items = formats.expand_instructions(formats.load_episodes(split_file(root, "train")))
    rng = np.random.default_rng(seed)
    picked = [items[i] for i in rng.choice(len(items), size=batch, replace=len(items) < batch)]
    world = World.from_connectivity_dir(root / "connectivity", sorted({e.scan for e in picked}))
    blank = np.zeros((N_VIEWS, 1), dtype=np.float32)
    env = BatchEnv(world, lambda scan, viewpoint: blank, max_steps=steps + 1)
    obs = env.reset(picked)
    counts = []
    for _ in range(steps):
        counts.append([o.action_count for o in obs])
        obs = env.step([int(rng.integers(1, o.action_count)) if o.action_count > 1 else 0 for o in obs])
    return np.array(counts)


class Workload:
    """Random inputs shaped by ``counts``: tokens, per-step features and teacher actions."""

    def __init__(self, cfg: AgentConfig, counts: np.ndarray, seed: int) -> None:
        gen = torch.Generator().manual_seed(seed)
        steps, batch = counts.shape
        self.counts = counts
        self.lengths = torch.randint(INSTRUCTION_WORDS[0], INSTRUCTION_WORDS[1] + 1, (batch,), generator=gen)
        self.lengths[0] = INSTRUCTION_WORDS[1]
        self.tokens = torch.randint(3, VOCAB_SIZE, (batch, int(self.lengths.max())), generator=gen)
        self.tokens[torch.arange(self.tokens.shape[1])[None] >= self.lengths[:, None]] = 0
        self.features, self.actions = [], []
        for t in range(steps):
            n = torch.from_numpy(counts[t])
            feats = torch.randn(batch, int(n.max()), cfg.feature_dim, generator=gen).abs_()
            feats[:, 0] = 0.0
            feats[torch.arange(feats.shape[1])[None] >= n[:, None]] = 0.0
            self.features.append(feats)
            self.actions.append((torch.rand(batch, generator=gen) * n).long())
        self.progress_targets = torch.rand(steps, batch, generator=gen)
        self.masks = [
            torch.arange(f.shape[1])[None] < torch.from_numpy(n)[:, None]
            for f, n in zip(self.features, counts, strict=True)
        ]

    def to(self, device: torch.device) -> Workload:
        """The same inputs on ``device`` (lengths stay on the host, where packing reads them)."""
        self.tokens = self.tokens.to(device)
        self.features = [f.to(device) for f in self.features]
        self.masks = [m.to(device) for m in self.masks]
        self.actions = [a.to(device) for a in self.actions]
        self.progress_targets = self.progress_targets.to(device)
        return self


def model_decode(model: SelfMonitoringAgent, w: Workload, encoded, source: Callable, precision: str = FLOAT32) -> list:
    """The model's decoder loop; ``source(t, features, mask)`` gives step t's candidates (tables in ``precision``)."""
    state = model.initial_state(encoded)
    outputs = []
    for t, (feats, mask) in enumerate(zip(w.features, w.masks, strict=True)):
        projected = source(t, feats, mask)
        if isinstance(projected, CandidateTable):
            out = folded.step(model, encoded, state, projected, mask, precision)
        else:
            out = model.step(encoded, state, projected, mask)
        outputs.append(out)
        state = model.advance(out, projected, w.actions[t])
    return outputs


def model_episode(
    model: SelfMonitoringAgent,
    w: Workload,
    cache: ProjectionCache | None = None,
    keys: list | None = None,
    fold: bool = True,
) -> list:
    """Encode + decode: with ``cache`` (eval) the inference path -- per-viewpoint g(v) and
    tables (+ folded instructions when ``fold``); without, g(v) at every step (training)."""
    encoded = model.encode(w.tokens, w.lengths) if cache is None else cache.encode(w.tokens, w.lengths)
    if cache is not None:
        source = lambda t, feats, mask: cache.lookup(keys[t], feats, mask)  # noqa: E731
        if fold:
            encoded = folded.fold_instructions(model, encoded)
    elif w.tokens.device.type == "cuda":  # what training runs there (DeviceEnv): no count of the real rows
        source = lambda t, feats, mask: model.project_padded(feats, mask)  # noqa: E731
    else:
        source = lambda t, feats, mask: model.project(feats, mask)  # noqa: E731
    return model_decode(model, w, encoded, source, FLOAT32 if cache is None else cache.precision)


def naive_decode(naive: NaiveAgent, w: Workload, encoded) -> list:
    context, words_mask, h, c = encoded
    prev = h.new_zeros(h.shape[0], naive.cfg.projected)
    outputs = []
    for t, feats in enumerate(w.features):
        counts = w.counts[t].tolist()
        projected, _ = naive.project(feats, counts)
        logits, progress, h, c = naive.step(context, words_mask, h, c, prev, projected, counts)
        outputs.append((logits, progress))
        prev = torch.stack([projected[b, a] for b, a in enumerate(w.actions[t].tolist())])
    return outputs


def naive_episode(naive: NaiveAgent, w: Workload) -> list:
    return naive_decode(naive, w, naive.encode(w.tokens, w.lengths.tolist()))


def episode_loss(outputs: list, w: Workload, cfg: AgentConfig) -> torch.Tensor:
    active = torch.ones(len(w.lengths), dtype=torch.bool, device=w.tokens.device)
    terms = []
    for t, out in enumerate(outputs):
        if not isinstance(out, StepOutput):  # naive: (logits, progress)
            out = model_output_like(*out)
        terms.append(loss_terms(out, w.actions[t], w.progress_targets[t], active))
    return combine_losses(terms, cfg.loss_lambda)


def model_output_like(logits: torch.Tensor, progress: torch.Tensor) -> StepOutput:
    empty = logits.new_zeros(0)
    return StepOutput(logits, progress, empty, empty, DecoderState(empty, empty, empty))


# ---------------------------------------------------------------------------- checks and timing


def check_agreement(model: SelfMonitoringAgent, train_w: Workload, infer_w: Workload) -> str:
    """Both implementations compute the same thing (else the timings compare nothing)."""
    naive = NaiveAgent(model)
    model.eval()
    with torch.no_grad():
        cache = ProjectionCache(model)
        keys = [[("walk", t, b) for b in range(len(infer_w.lengths))] for t in range(len(infer_w.features))]
        ours_and_theirs = zip(model_episode(model, infer_w, cache, keys), naive_episode(naive, infer_w), strict=False)
        for ours, theirs in ours_and_theirs:
            real = torch.isfinite(theirs[0])
            assert torch.equal(real, torch.isfinite(ours.logits)), "masks differ"
            assert torch.allclose(ours.logits[real], theirs[0][real], rtol=1e-4, atol=1e-3), "eval logits differ"
            assert torch.allclose(ours.progress, theirs[1], atol=1e-5), "eval progress differs"
    # training mode with dropout off: identical loss and gradients
    dropouts = [mod for mod in model.modules() if isinstance(mod, torch.nn.Dropout)]
    saved = [d.p for d in dropouts]
    for d in dropouts:
        d.p = 0.0
    model.train()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    grads = []
    for run in (lambda: model_episode(model, train_w), lambda: naive_episode(naive, train_w)):
        model.load_state_dict(state)  # same batch-norm running statistics for both
        model.zero_grad(set_to_none=True)
        loss = episode_loss(run(), train_w, model.cfg)
        loss.backward()
        grads.append(
            (loss.item(), model.project_features[1].weight.grad.clone(), model.decoder_cell.weight_hh.grad.clone())
        )
    for d, p in zip(dropouts, saved, strict=False):
        d.p = p
    model.load_state_dict(state)
    (loss_a, fc_a, hh_a), (loss_b, fc_b, hh_b) = grads
    assert abs(loss_a - loss_b) < 1e-4 * max(1.0, abs(loss_a)), (loss_a, loss_b)
    for ours, theirs in ((fc_a, fc_b), (hh_a, hh_b)):
        # float32 sums in another order differ by up to ~3e-4 of the largest gradient on entries near 0
        torch.testing.assert_close(ours, theirs, rtol=1e-3, atol=1e-3 * float(theirs.abs().max()))
    return f"outputs agree (eval logits/progress; train loss {loss_a:.5f} vs {loss_b:.5f}, gradients)"


def precision_agreement(model: SelfMonitoringAgent, w: Workload) -> str:
    """How far each low precision's logits and progress are from float32's on the walk, and its argmax."""
    model.eval()
    keys = [[("walk", t)] for t in range(len(w.features))]
    with torch.no_grad():
        runs = {
            p: model_episode(model, w, ProjectionCache(model, precision=p), keys, fold=False) for p in WEIGHT_PRECISIONS
        }
    parts = []
    for precision in WEIGHT_PRECISIONS[1:]:
        pairs = list(zip(runs[FLOAT32], runs[precision], strict=True))
        real = [torch.isfinite(a.logits) for a, _ in pairs]
        logit = max(float((a.logits[r] - b.logits[r]).abs().max()) for (a, b), r in zip(pairs, real, strict=True))
        progress = max(float((a.progress - b.progress).abs().max()) for a, b in pairs)
        same = sum(int(torch.equal(a.logits.argmax(1), b.logits.argmax(1))) for a, b in pairs)
        diffs = f"max |logit diff| {logit:.2g}, |progress diff| {progress:.2g}"
        parts.append(f"{precision}: {diffs}, argmax {same}/{len(pairs)}")
    return "; ".join(parts)


def _finish() -> None:
    """Wait for queued GPU work, so a timing covers it (nothing on the CPU)."""
    if torch.cuda.is_initialized():
        torch.cuda.synchronize()


def timed(fn: Callable[[], object], repeats: int, inner: int) -> list[float]:
    """Seconds per call of ``fn`` for each of ``repeats`` rounds of ``inner`` calls."""
    out = []
    for _ in range(repeats):
        _finish()
        start = time.perf_counter()
        for _ in range(inner):
            fn()
        _finish()
        out.append((time.perf_counter() - start) / inner)
    return out


def interleaved(fns: dict[str, Callable[[], object]], repeats: int, inner: int) -> dict[str, list[float]]:
    """Round-robin rounds, so background load hits every variant alike."""
    results: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            results[name] += timed(fn, 1, inner)
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, default=None, help="graph to draw candidate counts from")
    parser.add_argument("--threads", type=int, nargs="+", default=[os.cpu_count() or 1])
    parser.add_argument("--repeats", type=int, default=7, help="timing rounds; best and median are reported")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="where both implementations run (cpu, cuda)")
    args = parser.parse_args()
    device = torch.device(args.device)
    precisions = WEIGHT_PRECISIONS if device.type == "cpu" else (FLOAT32,)  # low precision: CPU kernels

    tmp = None
    root = args.dataset or default_dataset_dir()
    if not split_file(root, "train").is_file():
        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name)
        generate(root, SyntheticConfig(scale=0.1), progress=False)
    train_counts = candidate_counts(root, args.batch, args.steps, args.seed)
    walk_counts = candidate_counts(root, 1, args.steps, args.seed + 1)
    if tmp is not None:
        tmp.cleanup()

    torch.manual_seed(args.seed)
    cfg = AgentConfig.preset("paper")
    model = SelfMonitoringAgent(cfg, VOCAB_SIZE).to(device)
    train_w = Workload(cfg, train_counts, args.seed).to(device)
    infer_w = Workload(cfg, walk_counts, args.seed + 1).to(device)
    # give batch norm realistic running statistics before eval timings
    model.train()
    with torch.no_grad():
        model_episode(model, train_w)
    naive = NaiveAgent(model)
    agreement = check_agreement(model, train_w, infer_w)
    rounding = precision_agreement(model, infer_w) if device.type == "cpu" else "float32 weights only"

    real = train_counts.sum() / train_counts.size
    print(
        f"paper preset ({sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters), torch "
        f"{torch.__version__}, {os.cpu_count()} CPUs, on {device}; {agreement}; {rounding}"
    )
    print(
        f"training batch: {args.batch} x {args.steps} steps, actions per row mean {real:.2f}, padded width per "
        f"step mean {train_counts.max(1).mean():.1f}; inference walk actions per step {walk_counts[:, 0].tolist()}; "
        f"best of {args.repeats} (median)"
    )
    print()
    print("| threads | measurement | model | naive reference | naive / model |")
    print("|---:|---|---:|---:|---:|")
    steps = args.steps
    keys = [[("walk", t)] for t in range(steps)]
    for threads in args.threads:
        torch.set_num_threads(threads)
        model.eval()
        with torch.no_grad():
            encoded = model.encode(infer_w.tokens, infer_w.lengths)
            folded_encoded = folded.fold_instructions(model, encoded)
            naive_encoded = naive.encode(infer_w.tokens, infer_w.lengths.tolist())
            warm = ProjectionCache(model)
            for _ in range(warm.table_after):  # fill: g(v) and a table per viewpoint of the walk
                model_episode(model, infer_w, warm, keys)
            assert warm.tables_built == steps
            masks = [torch.ones(1, int(n), dtype=torch.bool, device=device) for n in walk_counts[:, 0]]
            projected = [model.project(f, m) for f, m in zip(infer_w.features, masks, strict=False)]

            def cold_steps(precision: str) -> list:  # every viewpoint new: g(v) (and a table) at every step
                cache = ProjectionCache(model, precision=precision)
                return model_decode(model, infer_w, encoded, lambda t, f, m: cache.lookup(keys[t], f, m), precision)

            fns = {
                "step_cached": lambda: model_decode(
                    model, infer_w, folded_encoded, lambda t, f, m: warm.lookup(keys[t], f, m)
                ),
                "step_plain": lambda: model_decode(model, infer_w, encoded, lambda t, f, m: projected[t]),
                "naive_step": lambda: naive_decode(naive, infer_w, naive_encoded),
                "naive_episode": lambda: naive_episode(naive, infer_w),
            }
            for precision in precisions:
                fns[f"cold_step_{precision}"] = lambda p=precision: cold_steps(p)
                fns[f"episode_cold_{precision}"] = lambda p=precision: model_episode(
                    model, infer_w, ProjectionCache(model, precision=p), keys, fold=False
                )
            for fn in fns.values():  # warm-up
                fn()
            inference = interleaved(fns, args.repeats, inner=20)
            # what the cache computes once per viewpoint (g(v); its table) and per instruction
            fill_g = timed(lambda: model.project(infer_w.features[0], masks[0]), args.repeats, inner=20)
            fill_table = timed(lambda: folded.candidate_table(model, projected[0]), args.repeats, inner=20)
            fold_text = timed(lambda: folded.fold_instructions(model, encoded), args.repeats, inner=20)
            # The read bound of a step: one matrix-vector product over as many bytes as the
            # decoder's weights (all but the encoder's), which a batch-1 step reads once each.
            step_bytes = sum(
                p.numel() * p.element_size()
                for name, p in model.named_parameters()
                if not name.startswith(("encoder.", "embedding.", "init_state."))
            )
            weights = torch.randn(step_bytes // (4 * 1024), 1024, device=device)
            vector = torch.randn(1, weights.shape[0], device=device)
            read_bound = timed(lambda: vector @ weights, args.repeats, inner=20)
        model.train()

        def train_model() -> None:
            model.zero_grad(set_to_none=True)
            episode_loss(model_episode(model, train_w), train_w, cfg).backward()

        def train_naive() -> None:
            model.zero_grad(set_to_none=True)
            episode_loss(naive_episode(naive, train_w), train_w, cfg).backward()

        train_model(), train_naive()  # warm-up
        training = interleaved({"model": train_model, "naive": train_naive}, args.repeats, inner=1)

        def cell(seconds: list[float], per: int = 1) -> str:
            return f"{1e3 * min(seconds) / per:.3f} ({1e3 * statistics.median(seconds) / per:.3f})"

        def ratio(slow: list[float], fast: list[float]) -> str:
            return f"{min(slow) / min(fast):.2f}x ({statistics.median(slow) / statistics.median(fast):.2f}x)"

        rows = [
            (
                "inference ms/step, batch 1, cached tables + folded instruction",
                inference["step_cached"],
                inference["naive_step"],
                steps,
            ),
            (
                "inference ms/step, batch 1, g(v) cached, unfolded step",
                inference["step_plain"],
                inference["naive_step"],
                steps,
            ),
            *(
                (
                    f"inference ms/step, batch 1, every viewpoint new (g(v) + step), {precision} weights",
                    inference[f"cold_step_{precision}"],
                    inference["naive_step"],
                    steps,
                )
                for precision in precisions
            ),
            *(
                (
                    f"inference ms/episode, batch 1, encode + {steps} steps, all viewpoints new, {precision} weights",
                    inference[f"episode_cold_{precision}"],
                    inference["naive_episode"],
                    1,
                )
                for precision in precisions
            ),
            (
                f"training ms/episode, batch {args.batch}, {steps} steps, fwd+bwd",
                training["model"],
                training["naive"],
                1,
            ),
        ]
        for label, ours, theirs, per in rows:
            print(f"| {threads} | {label} | {cell(ours, per)} | {cell(theirs, per)} | {ratio(theirs, ours)} |")
        print(
            f"| {threads} | once per viewpoint ({walk_counts[0, 0]} actions): g(v) / its table, ms | "
            f"{cell(fill_g)} / {cell(fill_table)} | - | - |"
        )
        print(
            f"| {threads} | once per instruction ({int(infer_w.lengths[0])} words): fold_instructions, ms | "
            f"{cell(fold_text)} | - | - |"
        )
        print(
            f"| {threads} | read bound: one matrix-vector product over the decoder's {step_bytes / 1e6:.1f} MB "
            f"of weights, ms | {cell(read_bound)} | - | - |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
