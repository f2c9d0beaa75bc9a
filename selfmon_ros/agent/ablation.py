"""The paper's Table 2 on our benchmark: train the ablation rows, evaluate, tabulate, plot.

Trained rows are :data:`TRAINED` (one ``compact`` run per row and seed, ``--jobs`` at a
time, one torch thread each; a finished run is reused, so re-running regenerates the
table); inference-only rows (:data:`EVALUATED`) decode those models with progress
inference (the text's rule, and the released code's rollback) or beam search; ``random``
and (``--oracle``) the shortest path frame them. It
writes ``table.md``, ``results.json``, ``attention.png`` (the paper's Fig. 3) and
``progress.png`` (Fig. 4) and ``training.png`` (success on the selecting split against
iterations, per row and seed). Commands that made the shipped reports: reports/*.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from graph_sim.baselines import oracle_submission, random_submission
from graph_sim.command import run_command
from graph_sim.dataset import (
    FEATURES_FILE,
    DatasetPaths,
    default_dataset_dir,
    named_episode_files,
    resolve_dataset,
    split_file,
)
from graph_sim.features import FEATURE_SOURCES, FeatureSpec
from selfmon_ros.agent.ablation_report import (
    curve_table,
    format_pooled,
    format_tables,
    plot_training_curves,
    read_saved_results,
    write_figures,
)
from selfmon_ros.agent.ablation_rows import EVALUATED, SPLITS, TRAINED, Decoding, TrainedRow, run_name
from selfmon_ros.agent.config import add_set_argument
from selfmon_ros.agent.modes import ROLLBACK_WIDTH
from selfmon_ros.agent.runlog import read_log, training_seconds


@dataclass(frozen=True)
class Experiment:
    """What every row trains on and is evaluated on.

    ``data_args`` are the ``selfmon_ros.agent train`` data options (a ``--dataset`` or files
    by path), ``extra_sets`` config overrides shared by every row (e.g. ``feature_dim``),
    ``evaluation`` the split name -> episode files scored in the table.
    """

    data_args: tuple[str, ...]
    connectivity: Path
    evaluation: dict[str, tuple[Path, ...]]
    features: FeatureSpec
    extra_sets: tuple[str, ...] = ()

    @property
    def splits(self) -> tuple[str, ...]:
        return tuple(self.evaluation)


def _agent_train(*args: str) -> list[str]:
    """The command line of ``python -m selfmon_ros.agent train ARGS``."""
    return [sys.executable, "-m", "selfmon_ros.agent", "train", *args]


def _train_command(
    row: TrainedRow, experiment: Experiment, out: Path, iterations: int, eval_every: int, seed: int
) -> list[str]:
    sets = [*row.overrides, f"iterations={iterations}", f"eval_every={eval_every}", f"seed={seed}"]
    set_args = [a for s in [*sets, *experiment.extra_sets] for a in ("--set", s)]
    return _agent_train("--preset", "compact", *experiment.data_args, "--out", str(out), "--quiet", *set_args)


def _finished(run_dir: Path, iterations: int) -> bool:
    if not (run_dir / "best.pt").is_file():
        return False
    records = read_log(run_dir)
    return bool(records) and records[-1].get("iteration", 0) >= iterations


def train_rows(
    rows: Sequence[TrainedRow],
    experiment: Experiment,
    runs: Path,
    iterations: int,
    eval_every: int,
    seeds: Sequence[int],
    jobs: int,
) -> dict[str, float]:
    """Run every (seed, row) training ``jobs`` at a time (1 torch thread each); wall seconds per run."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    pending = [
        (row, seed) for seed in seeds for row in rows if not _finished(runs / run_name(row.run, seed), iterations)
    ]
    running: list[tuple[str, str, subprocess.Popen, float]] = []
    seconds: dict[str, float] = {}
    while pending or running:
        while pending and len(running) < jobs:
            row, seed = pending.pop(0)
            name = run_name(row.run, seed)
            out = runs / name
            if (out / "last.pt").exists():  # an interrupted or shorter run: resume it
                cmd = _agent_train("--out", str(out), "--resume", "--quiet", *experiment.data_args)
                cmd += ["--set", f"iterations={iterations}"]
            else:
                cmd = _train_command(row, experiment, out, iterations, eval_every, seed)
            runs.mkdir(parents=True, exist_ok=True)
            log = open(runs / f"{name}.train.log", "a")
            print(f"training {row.name} (seed {seed}): {' '.join(cmd[1:])}", flush=True)
            proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
            running.append((row.name, name, proc, time.time()))
        time.sleep(2.0)
        for item in list(running):
            label, name, proc, start = item
            if proc.poll() is not None:
                running.remove(item)
                seconds[name] = time.time() - start
                if proc.returncode != 0:
                    raise RuntimeError(
                        f"training {label} failed (exit {proc.returncode}); see {runs / (name + '.train.log')}"
                    )
                print(f"trained {name} in {seconds[name]:.0f} s", flush=True)
    return seconds


def evaluate_rows(
    experiment: Experiment,
    runs: Path,
    seeds: Sequence[int],
    decoding: Decoding,
    evaluated: Sequence[tuple[str, str, str]] = EVALUATED,
    oracle: bool = False,
) -> dict[str, dict]:
    """Every row on every evaluation split for every seed, then the mean and spread over seeds.

    Also keeps seed 0's per-step records of the full agent (greedy) on the last split for the figures.
    """
    import torch

    from selfmon_ros.agent.data import load_navigation_data

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    data = load_navigation_data(experiment.connectivity, experiment.evaluation, experiment.features)
    results: dict[str, dict] = {}
    for split in experiment.splits:
        items = data.splits[split]
        walks = random_submission(data.world, items, seed=0)
        results.setdefault("random", {})[split] = {"final": data.score(split, walks)}
        if oracle:
            results.setdefault("oracle", {})[split] = {"final": data.score(split, oracle_submission(data.world, items))}
    per_seed: dict[str, dict[str, list[dict]]] = {}
    for seed in seeds:
        _evaluate_seed(data, experiment.splits, runs, seed, decoding, evaluated, per_seed, results)
    for name, splits in per_seed.items():
        for split, rows in splits.items():
            merged = results.setdefault(name, {}).setdefault(split, {})
            merged["per_seed"] = rows
            for kind in ("final", "leaderboard"):
                keys = rows[0][kind].keys()
                merged[kind] = {k: float(np.mean([r[kind][k] for r in rows])) for k in keys}
                merged[f"{kind}_std"] = {k: float(np.std([r[kind][k] for r in rows])) for k in keys}
    return results


def _evaluate_seed(
    data,
    splits: Sequence[str],
    runs: Path,
    seed: int,
    decoding: Decoding,
    evaluated: Sequence[tuple[str, str, str]],
    per_seed: dict,
    results: dict,
) -> None:
    from selfmon_ros.agent.checkpoint import load_agent
    from selfmon_ros.agent.inference import evaluate_result, metrics_per_episode, run_inference, write_outputs
    from selfmon_ros.agent.monitor import FAILURE_KINDS, failure

    models = {}
    by_id = {split: {e.instr_id: e for e in data.splits[split]} for split in splits}
    figure_split = splits[-1]
    for name, base_run, mode in evaluated:
        run = run_name(base_run, seed)
        if run not in models:
            models[run] = load_agent(runs / run / "best.pt")
        model, checkpoint = models[run]
        for split in splits:
            start = time.perf_counter()
            cfg = checkpoint.config.replace(beam_size=decoding.beam_size)
            result = run_inference(
                model,
                checkpoint.vocab,
                data.world,
                data.feature,
                data.splits[split],
                mode,
                cfg,
                progress_margin=decoding.progress_margin,
                rollback_width=decoding.rollback_width,
            )
            row = evaluate_result(result, data.world, data.splits[split])
            row.update(seconds=time.perf_counter() - start, iteration=checkpoint.iteration, seed=seed)
            scores = metrics_per_episode(result, data.world, data.splits[split])["final"]
            row["per_episode"] = {k: [m.success, m.spl] for k, m in scores.items()}  # for the paired tests
            ended = Counter(failure(d, by_id[split][d.instr_id], data.world) for d in result.episodes)
            row["failures"] = {kind: ended.get(kind, 0) for kind in FAILURE_KINDS}
            per_seed.setdefault(name, {}).setdefault(split, []).append(row)
            outputs = runs / "outputs" / f"{run}_{mode}_{split}"
            write_outputs(result, outputs)
            if seed == 0 and base_run == "selfmon" and mode == "greedy" and split == figure_split:
                results["_records"] = [(e.instr_id, scores[e.instr_id].success, e.records) for e in result.episodes]
                results["_figure_split"] = split
            print(
                f"evaluated {name} [{mode}] seed {seed} on {split}: SR {row['final']['success']:.3f} "
                f"in {row['seconds']:.1f} s; wrote {outputs}",
                flush=True,
            )


def run_costs(runs: Path, rows: Sequence[TrainedRow], seeds: Sequence[int]) -> dict[str, dict[str, float]]:
    """Wall time, iterations/s and peak memory of each training run, from its own log."""
    costs = {}
    for name in (run_name(row.run, seed) for seed in seeds for row in rows):
        lines = read_log(runs / name)
        if not lines:
            continue
        costs[name] = {
            "iterations": lines[-1]["iteration"],
            "elapsed_s": training_seconds(lines),
            "max_rss_mb": max(r.get("max_rss_mb", 0.0) for r in lines),
            "iterations_per_s": float(np.mean([r["iterations_per_s"] for r in lines])),
            "best_iteration": max((r["iteration"] for r in lines if r.get("best")), default=0),
        }
    return costs


def _options(**values: object) -> list[str]:
    """``--NAME VALUE`` for each value that is set (``feature_source`` -> ``--feature-source``)."""
    return [a for name, value in values.items() if value for a in (f"--{name.replace('_', '-')}", str(value))]


def experiment_from_args(args: argparse.Namespace) -> Experiment:
    """The dataset directory (default: the synthetic benchmark), or files by path."""
    extra = tuple(args.overrides)
    if args.connectivity is None:
        dataset = args.dataset or default_dataset_dir()
        paths = DatasetPaths(dataset / "connectivity", (), dataset / FEATURES_FILE, args.feature_source)
        data_args = ["--dataset", str(dataset), *_options(feature_source=args.feature_source)]
        own_splits = {s: (split_file(dataset, s),) for s in SPLITS}
        evaluation = named_episode_files(args.eval_episodes) if args.eval_episodes else own_splits
        source = args.feature_source or "synthetic"
        return Experiment(tuple(data_args), paths.connectivity, evaluation, paths.feature_spec(source), extra)
    if not (args.train_episodes and args.val_episodes and args.eval_episodes):
        raise ValueError("--connectivity needs --train-episodes, --val-episodes and --eval-episodes")
    data_args = ["--connectivity", str(args.connectivity), "--train-episodes", *map(str, args.train_episodes)]
    data_args += ["--val-episodes", *args.val_episodes]
    data_args += _options(feature_source=args.feature_source, features=args.features, select=args.select)
    paths = resolve_dataset(connectivity=args.connectivity, features=args.features, feature_source=args.feature_source)
    evaluation = named_episode_files(args.eval_episodes)
    return Experiment(tuple(data_args), args.connectivity, evaluation, paths.feature_spec("tsv"), extra)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, help="default: the synthetic benchmark")
    parser.add_argument("--connectivity", type=Path, help="graphs of a dataset named by path")
    parser.add_argument("--train-episodes", type=Path, nargs="+", metavar="FILE")
    val_help = "validation split(s) the training runs log and select by"
    parser.add_argument("--val-episodes", nargs="+", metavar="[NAME=]FILE", help=val_help)
    eval_help = "split(s) the table reports (default: the dataset's val_seen and val_unseen)"
    parser.add_argument("--eval-episodes", nargs="+", metavar="[NAME=]FILE", help=eval_help)
    parser.add_argument("--features", type=Path)
    parser.add_argument("--feature-source", choices=FEATURE_SOURCES)
    parser.add_argument("--select", metavar="NAME", help="validation split that selects best.pt")
    add_set_argument(parser, "config override shared by every trained row (e.g. feature_dim=146)")
    parser.add_argument("--skip", action="append", default=[], metavar="ROW", help="leave a row out (repeatable)")
    parser.add_argument("--oracle", action="store_true", help="add the shortest-path oracle row")
    parser.add_argument("--runs", type=Path, help="where training runs are written / reused (required to run rows)")
    parser.add_argument("--out", type=Path, required=True, help="report directory (table.md, plots)")
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--eval-every", type=int, default=200)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (one run per row and seed)")
    parser.add_argument("--jobs", type=int, default=2, help="trainings at a time")
    parser.add_argument("--beam-size", type=int, default=15, help="beam width of the beam rows (the paper's 15)")
    margin_help = "text-rule row: walk back only when the estimate falls by more than this (default 0: any fall)"
    parser.add_argument("--progress-margin", type=float, default=0.0, help=margin_help)
    width_help = f"rollback row: candidates per viewpoint (default {ROLLBACK_WIDTH}, the released code's beam size)"
    parser.add_argument("--rollback-width", type=int, default=ROLLBACK_WIDTH, help=width_help)
    tables_help = (
        "only write OUT/table.md again from an ablation's results.json (nothing trained or evaluated): "
        "an older report gets the tables added since; with --runs, OUT/training.png too, from the runs' logs; "
        "several files of independent runs of one protocol: the rows trained alike in all, their claims pooled"
    )
    parser.add_argument("--tables-from", type=Path, nargs="+", metavar="RESULTS_JSON", help=tables_help)
    args = parser.parse_args(argv)
    if args.tables_from is not None:
        return run_command("selfmon_ros.agent.ablation", lambda: _tables_from(args))
    if args.runs is None:
        parser.error("--runs is required (unless --tables-from)")
    known = {n for n, _, _ in EVALUATED}
    unknown = sorted(set(args.skip) - known)
    if unknown:
        parser.error(f"--skip: unknown row(s) {unknown}; rows are {sorted(known)}")
    evaluated = [e for e in EVALUATED if e[0] not in args.skip]
    return run_command("selfmon_ros.agent.ablation", lambda: _ablation(args, evaluated))


def _trained_rows(evaluated: Sequence[tuple[str, str, str]]) -> list[TrainedRow]:
    """The trained rows whose runs the evaluated rows decode."""
    needed = {run for _, run, _ in evaluated}
    return [r for r in TRAINED if r.run in needed]


def _environment() -> dict[str, str]:
    """Where the rows ran: a training's float arithmetic, so its walks, differ across torch builds and CPU kernels."""
    import platform

    import torch

    return {
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "machine": platform.machine(),
        "python": platform.python_version(),
    }


def _ablation(args: argparse.Namespace, evaluated: list) -> int:
    rows = _trained_rows(evaluated)
    experiment = experiment_from_args(args)
    args.out.mkdir(parents=True, exist_ok=True)
    seconds = train_rows(rows, experiment, args.runs, args.iterations, args.eval_every, args.seeds, args.jobs)
    decoding = Decoding(args.beam_size, args.progress_margin, args.rollback_width)
    results = evaluate_rows(experiment, args.runs, args.seeds, decoding, evaluated, args.oracle)
    if not write_figures(results, args.out):
        print("no attention and progress figures: they draw the '+ progress monitor' row, which was skipped")
    plot_training_curves(args.runs, rows, args.seeds, args.out)
    table = format_tables(results, args.iterations, args.seeds, decoding, experiment.splits, evaluated)
    _write_table(args.out, table + _with_newline(curve_table(args.runs, rows, args.seeds)))
    costs = run_costs(args.runs, rows, args.seeds)
    summary = dict(
        results=results,
        train_seconds=seconds,
        runs=costs,
        iterations=args.iterations,
        seeds=args.seeds,
        decoding=asdict(decoding),
        environment=_environment(),
    )
    (args.out / "results.json").write_text(json.dumps(summary, indent=1))
    written = f"{args.out / 'table.md'}, {args.out / 'results.json'} and the figures in {args.out}"
    print(f"selfmon_ros.agent.ablation: wrote {written}", file=sys.stderr)
    for name, cost in costs.items():
        print(
            f"{name}: {cost['iterations']} iterations in {cost['elapsed_s'] / 60:.1f} min "
            f"({cost['iterations_per_s']:.2f} it/s), peak memory {cost['max_rss_mb']:.0f} MB, "
            f"best at iteration {cost['best_iteration']}"
        )
    return 0


def _tables_from(args: argparse.Namespace) -> int:
    """table.md of saved results: one results.json's own tables, or several runs' claims pooled.

    A results.json written before the decoding was recorded takes the command's options.
    """
    options = Decoding(args.beam_size, args.progress_margin, args.rollback_width)
    saved = [read_saved_results(path, options) for path in args.tables_from]
    written = [args.out / "table.md"]
    if len(saved) > 1:
        if args.runs is not None:
            raise ValueError("--runs draws one run's training curves: give it with a single --tables-from file")
        table = format_pooled(saved)
    else:
        (one,) = saved
        evaluated = [e for e in EVALUATED if e[0] in one.names]
        table = format_tables(one.results, one.iterations, one.seeds, one.decoding, one.splits, evaluated)
        if args.runs is not None:  # the runs' own logs give the curves; nothing is evaluated
            rows = _trained_rows(evaluated)
            args.out.mkdir(parents=True, exist_ok=True)
            curves = plot_training_curves(args.runs, rows, one.seeds, args.out)
            if curves is None:  # refused before table.md is touched
                raise ValueError(f"--runs {args.runs}: no training log (log.jsonl) of these rows and seeds")
            written.append(curves)
            table += _with_newline(curve_table(args.runs, rows, one.seeds))
    args.out.mkdir(parents=True, exist_ok=True)
    _write_table(args.out, table)
    sources = ", ".join(map(str, args.tables_from))
    print(f"selfmon_ros.agent.ablation: wrote {' and '.join(map(str, written))} (from {sources})", file=sys.stderr)
    return 0


def _with_newline(lines: list[str]) -> str:
    return "\n".join(lines) + "\n" if lines else ""


def _write_table(out: Path, table: str) -> None:
    """OUT/table.md, and the table on standard output."""
    (out / "table.md").write_text(table)
    print(table)


if __name__ == "__main__":
    sys.exit(main())
