"""The paper's Table 2 on our benchmark: train the ablation rows, evaluate, tabulate, plot.

    python -m selfmon_ros.agent.ablation --out reports/ablation --runs DIR [--iterations N] [--jobs 2]

Trained rows (each one training run of the ``compact`` preset, same seed and iterations):

===================  =======================================================================
vision-blind         follower with ``use_vision=False`` (Thomason et al. 2019's unimodal ablation)
language-blind       follower with ``use_language=False``
baseline             Speaker-Follower panoramic follower (``arch=follower``)
co-grounding         co-grounding decoder, no progress monitor
+ progress monitor   co-grounding + progress monitor (the full agent; greedy decoding)
===================  =======================================================================

Inference-only rows reuse those models: ``+ progress inference`` (full agent, progress
inference), ``beam w/o PM`` (co-grounding model, beam search), ``beam + PM`` (full agent,
beam search). ``random`` is graph_sim's random agent. Training runs go to ``--runs`` (run
``--jobs`` at a time, one torch thread each); an existing finished run is reused, so the
command can be re-run to regenerate the table and plots. It writes ``table.md``,
``results.json``, ``attention.png`` (the paper's Fig. 3: where textual attention sits
over time) and ``progress.png`` (Fig. 4: progress-monitor output for successful vs
failed episodes) into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graph_sim import metrics
from graph_sim.baselines import random_submission
from graph_sim.dataset import default_dataset_dir

SPLITS = ("val_seen", "val_unseen")
TABLE_COLUMNS = ("nav_error", "success", "oracle_success", "spl", "ndtw")


@dataclass(frozen=True)
class TrainedRow:
    name: str
    run: str  # directory name under --runs
    overrides: tuple[str, ...]  # --set KEY=VALUE pairs over the compact preset


TRAINED = (  # in training order: the rows the others are compared with first
    TrainedRow("+ progress monitor", "selfmon", ("arch=selfmon", "progress_monitor=true")),
    TrainedRow("co-grounding", "cogrounding", ("arch=selfmon", "progress_monitor=false")),
    TrainedRow("baseline (follower)", "follower", ("arch=follower",)),
    TrainedRow("vision-blind", "vision_blind", ("arch=follower", "use_vision=false")),
    TrainedRow("language-blind", "language_blind", ("arch=follower", "use_language=false")),
)
# (row name, run, inference mode)
EVALUATED = (
    ("vision-blind", "vision_blind", "greedy"),
    ("language-blind", "language_blind", "greedy"),
    ("baseline (follower)", "follower", "greedy"),
    ("co-grounding", "cogrounding", "greedy"),
    ("+ progress monitor", "selfmon", "greedy"),
    ("+ progress inference", "selfmon", "progress"),
    ("beam w/o PM", "cogrounding", "beam"),
    ("beam + PM", "selfmon", "beam"),
)


def _train_command(row: TrainedRow, dataset: Path, out: Path, iterations: int, eval_every: int,
                   seed: int) -> list[str]:
    sets = [*row.overrides, f"iterations={iterations}", f"eval_every={eval_every}", f"seed={seed}"]
    return [sys.executable, "-m", "selfmon_ros.agent", "train", "--preset", "compact", "--dataset", str(dataset),
            "--out", str(out), "--quiet", *[a for s in sets for a in ("--set", s)]]


def run_name(run: str, seed: int) -> str:
    """Seed 0 keeps the plain name, so a one-seed report and its runs stay where they were."""
    return run if seed == 0 else f"{run}_s{seed}"


def _finished(run_dir: Path, iterations: int) -> bool:
    log = run_dir / "log.jsonl"
    if not (run_dir / "best.pt").is_file() or not log.is_file():
        return False
    lines = log.read_text().strip().splitlines()
    return bool(lines) and json.loads(lines[-1]).get("iteration", 0) >= iterations


def train_rows(rows: Sequence[TrainedRow], dataset: Path, runs: Path, iterations: int, eval_every: int,
               seeds: Sequence[int], jobs: int) -> dict[str, float]:
    """Run every (seed, row) training ``jobs`` at a time (1 torch thread each); wall seconds per run."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    pending = [(row, seed) for seed in seeds for row in rows if not _finished(runs / run_name(row.run, seed), iterations)]
    running: list[tuple[str, str, subprocess.Popen, float]] = []
    seconds: dict[str, float] = {}
    while pending or running:
        while pending and len(running) < jobs:
            row, seed = pending.pop(0)
            name = run_name(row.run, seed)
            out = runs / name
            if (out / "last.pt").exists():  # an interrupted or shorter run: resume it
                cmd = [sys.executable, "-m", "selfmon_ros.agent", "train", "--out", str(out), "--resume", "--quiet",
                       "--dataset", str(dataset), "--set", f"iterations={iterations}"]
            else:
                cmd = _train_command(row, dataset, out, iterations, eval_every, seed)
            runs.mkdir(parents=True, exist_ok=True)
            log = open(runs / f"{name}.train.log", "a")
            print(f"training {row.name} (seed {seed}): {' '.join(cmd[1:])}", flush=True)
            running.append((row.name, name, subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT),
                            time.time()))
        time.sleep(2.0)
        for item in list(running):
            label, name, proc, start = item
            if proc.poll() is not None:
                running.remove(item)
                seconds[name] = time.time() - start
                if proc.returncode != 0:
                    raise RuntimeError(f"training {label} failed (exit {proc.returncode}); see {runs / (name + '.train.log')}")
                print(f"trained {name} in {seconds[name]:.0f} s", flush=True)
    return seconds


def evaluate_rows(dataset: Path, runs: Path, seeds: Sequence[int], beam_size: int) -> dict[str, dict]:
    """Every row on both validation splits for every seed, then the mean and spread over seeds.

    Also keeps seed 0's per-step records of the full agent (greedy) for the figures.
    """
    import torch

    from selfmon_ros.agent.train import load_dataset_splits

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    data = load_dataset_splits(dataset, ["train", *SPLITS])
    results: dict[str, dict] = {}
    for split in SPLITS:
        items = data.splits[split]
        random = random_submission(data.world, items, seed=0)
        per = metrics.evaluate_trajectories({k: [s[0] for s in t] for k, t in random.items()},
                                            {e.instr_id: e.path for e in items}, data.world.distance_fn,
                                            {e.instr_id: e.scan for e in items})
        results.setdefault("random", {})[split] = {"final": metrics.aggregate(list(per.values()))}
    per_seed: dict[str, dict[str, list[dict]]] = {}
    for seed in seeds:
        _evaluate_seed(data, runs, seed, beam_size, per_seed, results)
    for name, splits in per_seed.items():
        for split, rows in splits.items():
            merged = results.setdefault(name, {}).setdefault(split, {})
            merged["per_seed"] = rows
            for kind in ("final", "leaderboard"):
                keys = rows[0][kind].keys()
                merged[kind] = {k: float(np.mean([r[kind][k] for r in rows])) for k in keys}
                merged[f"{kind}_std"] = {k: float(np.std([r[kind][k] for r in rows])) for k in keys}
    return results


def _evaluate_seed(data, runs: Path, seed: int, beam_size: int, per_seed: dict, results: dict) -> None:
    from selfmon_ros.agent.checkpoint import load_agent
    from selfmon_ros.agent.inference import evaluate_result, metrics_per_episode, run_inference, write_outputs

    models = {}
    for name, base_run, mode in EVALUATED:
        run = run_name(base_run, seed)
        if run not in models:
            models[run] = load_agent(runs / run / "best.pt")
        model, checkpoint = models[run]
        for split in SPLITS:
            start = time.perf_counter()
            cfg = checkpoint.config.replace(beam_size=beam_size)
            result = run_inference(model, checkpoint.vocab, data.world, data.feature, data.splits[split], mode, cfg)
            row = evaluate_result(result, data.world, data.splits[split])
            row["seconds"] = time.perf_counter() - start
            row["iteration"] = checkpoint.iteration
            row["seed"] = seed
            per_seed.setdefault(name, {}).setdefault(split, []).append(row)
            write_outputs(result, runs / "outputs" / f"{run}_{mode}_{split}")
            if seed == 0 and base_run == "selfmon" and mode == "greedy" and split == "val_unseen":
                success = {k: m.success for k, m in metrics_per_episode(result, data.world, data.splits[split])["final"].items()}
                results["_records"] = [(e.instr_id, success[e.instr_id], e.records) for e in result.episodes]
            print(f"evaluated {name} [{mode}] seed {seed} on {split}: SR {row['final']['success']:.3f} "
                  f"in {row['seconds']:.1f} s", flush=True)


def format_tables(results: Mapping[str, Mapping], iterations: int, seeds: Sequence[int], beam_size: int = 15) -> str:
    names = ["random", *[n for n, _, _ in EVALUATED]]
    spread = len(seeds) > 1
    lines = [f"Compact preset, {iterations} training iterations (batch 64), {len(seeds)} seed(s) "
             f"({', '.join(map(str, seeds))}); greedy decoding unless the row says otherwise; "
             + ("mean ± standard deviation over seeds; " if spread else "")
             + f"beam rows with {beam_size} beams; random is one run of graph_sim's random agent.", ""]
    head = "| row | " + " | ".join(f"{s} {c}" for s in SPLITS for c in ("NE", "SR", "OSR", "SPL", "nDTW")) + " |"
    lines += [head, "|---|" + "---:|" * (len(SPLITS) * len(TABLE_COLUMNS))]

    def cell(row: Mapping, std: Mapping | None, key: str, digits: int) -> str:
        text = f"{row[key]:.{digits}f}"
        return f"{text} ± {std[key]:.{digits}f}" if std is not None and spread else text

    for name in names:
        cells = []
        for split in SPLITS:
            entry = results[name][split]
            row, std = entry["final"], entry.get("final_std")
            cells += [cell(row, std, "nav_error", 2)] + [cell(row, std, c, 3) for c in TABLE_COLUMNS[1:]]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "Leaderboard-style trajectories (every traversed viewpoint logged; final path last):", "",
              "| row | split | NE | SR | OSR | SPL | TL |", "|---|---|---:|---:|---:|---:|---:|"]
    for name in ("+ progress inference", "beam w/o PM", "beam + PM"):
        for split in SPLITS:
            lb = results[name][split]["leaderboard"]
            lines.append(f"| {name} | {split} | {lb['nav_error']:.2f} | {lb['success']:.3f} | {lb['oracle_success']:.3f} "
                         f"| {lb['spl']:.3f} | {lb['length']:.1f} |")
    return "\n".join(lines) + "\n"


def plot_figures(records: Sequence[tuple[str, bool, list[dict]]], out: Path) -> None:
    """Fig. 3 (attention position over steps) and Fig. 4 (progress, success vs failure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bins = 20
    max_steps = max((len(r) for _, _, r in records), default=1)
    heat = np.zeros((bins, max_steps))
    counts = np.zeros(max_steps)
    curves: dict[bool, list[list[float]]] = {True: [], False: []}
    for _, success, steps in records:
        curves[success].append([s["progress"] for s in steps if s.get("progress") is not None])
        for t, s in enumerate(steps):
            attention = np.asarray(s["text_attention"], dtype=float)
            if attention.size == 0:
                continue
            position = (np.arange(attention.size) + 0.5) / attention.size
            heat[:, t] += np.histogram(position, bins=bins, range=(0, 1), weights=attention)[0]
            counts[t] += 1
    heat /= np.maximum(counts, 1)[None, :]
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.imshow(heat, aspect="auto", origin="lower", extent=(0.5, max_steps + 0.5, 0, 1), cmap="viridis")
    ax.set_xlabel("decoding step")
    ax.set_ylabel("position in instruction (0 = first word)")
    ax.set_title("Textual attention over time (full agent, val_unseen)")
    fig.tight_layout()
    fig.savefig(out / "attention.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 4))
    for success, colour in ((True, "tab:green"), (False, "tab:red")):
        runs = curves[success]
        if not runs:
            continue
        length = max(len(r) for r in runs)
        padded = np.full((len(runs), length), np.nan)
        for i, r in enumerate(runs):
            padded[i, : len(r)] = r
        mean, std = np.nanmean(padded, 0), np.nanstd(padded, 0)
        steps = np.arange(1, length + 1)
        ax.plot(steps, mean, color=colour, label=f"{'successful' if success else 'failed'} ({len(runs)})")
        ax.fill_between(steps, mean - std, mean + std, color=colour, alpha=0.2)
    ax.set_xlabel("decoding step")
    ax.set_ylabel("progress monitor output")
    ax.set_title("Progress estimates (full agent, val_unseen)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "progress.png", dpi=120)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, default=None, help="default: the synthetic benchmark")
    parser.add_argument("--runs", type=Path, required=True, help="where training runs are written / reused")
    parser.add_argument("--out", type=Path, required=True, help="report directory (table.md, plots)")
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--eval-every", type=int, default=200)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (one run per row and seed)")
    parser.add_argument("--jobs", type=int, default=2, help="trainings at a time")
    parser.add_argument("--beam-size", type=int, default=15, help="beam width of the beam rows (the paper's 15)")
    args = parser.parse_args(argv)
    dataset = args.dataset or default_dataset_dir()
    args.out.mkdir(parents=True, exist_ok=True)
    seconds = train_rows(TRAINED, dataset, args.runs, args.iterations, args.eval_every, args.seeds, args.jobs)
    results = evaluate_rows(dataset, args.runs, args.seeds, args.beam_size)
    plot_figures(results.pop("_records"), args.out)
    table = format_tables(results, args.iterations, args.seeds, args.beam_size)
    (args.out / "table.md").write_text(table)
    (args.out / "results.json").write_text(json.dumps({"results": results, "train_seconds": seconds,
                                                        "iterations": args.iterations, "seeds": args.seeds}, indent=1))
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
