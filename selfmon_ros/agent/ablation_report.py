"""The ablation's tables and figures, from its results: the paper's Table 2 with intervals, claims, failures.

Written by :mod:`selfmon_ros.agent.ablation` after a run, or again from saved ``results.json``
files (``--tables-from``); several files of independent runs of one protocol are pooled
(:func:`pool_results`), so a claim is judged over every training at once.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from selfmon_ros.agent import significance
from selfmon_ros.agent.ablation_rows import CLAIMS, DEFAULT_DECODING, EVALUATED, SPLITS, Decoding, TrainedRow, run_name
from selfmon_ros.agent.runlog import read_log

TABLE_COLUMNS = ("nav_error", "success", "oracle_success", "spl", "ndtw")


@dataclass(frozen=True)
class TrainingCurve:
    """One run's success on its selecting split, as its log recorded it."""

    seed: int
    split: str  # the first validation split logged: the one that selects (train --select)
    points: list[tuple[int, float]]  # (iteration, success)
    best: tuple[int, float] | None  # the checkpoint kept as best.pt: (iteration, success)


def training_curves(runs: Path, row: TrainedRow, seeds: Sequence[int]) -> list[TrainingCurve]:
    """The curves of one row's runs under ``runs`` (seeds without a log, or a log without validation, skipped)."""
    curves = []
    for seed in seeds:
        records = read_log(runs / run_name(row.run, seed))
        if not records:
            continue
        names = [k for k, v in records[-1].items() if k != "train" and isinstance(v, dict) and "success" in v]
        if not names:
            continue
        split = names[0]
        points = [(r["iteration"], r[split]["success"]) for r in records if split in r]
        best = [(r["iteration"], r[split]["success"]) for r in records if r.get("best") and split in r]
        curves.append(TrainingCurve(seed, split, points, best[-1] if best else None))
    return curves


def _mean_by_iteration(curves: Sequence[TrainingCurve]) -> dict[int, float]:
    """Mean success over the seeds that logged each iteration."""
    by_iteration: dict[int, list[float]] = {}
    for curve in curves:
        for iteration, success in curve.points:
            by_iteration.setdefault(iteration, []).append(success)
    return {i: float(np.mean(v)) for i, v in sorted(by_iteration.items())}


def plot_training_curves(runs: Path, rows: Sequence[TrainedRow], seeds: Sequence[int], out: Path) -> Path | None:
    """``training.png``: each trained row's success rate on the selecting split against iterations.

    One thin line per seed and their mean: where a row plateaus, and whether more iterations would help.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    drawn = split = None
    for index, row in enumerate(rows):
        colour = f"C{index}"
        curves = training_curves(runs, row, seeds)
        for curve in curves:
            split = curve.split
            ax.plot(*zip(*curve.points, strict=True), color=colour, alpha=0.3, linewidth=0.8)
        if curves:
            mean = _mean_by_iteration(curves)
            ax.plot(list(mean), list(mean.values()), color=colour, label=row.name, linewidth=2)
            drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("training iteration")
    ax.set_ylabel(f"{split} success rate (selects the checkpoint)")
    ax.set_title(f"Training curves ({len(seeds)} seed(s): thin lines; mean: thick)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "training.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


LATE_FRACTION = 0.25  # the late slope is fitted over this last share of a run's iterations


def _late_slope(mean: Mapping[int, float]) -> float | None:
    """Least-squares slope of a mean curve over the last quarter of its iterations, per 1000 iterations.

    A fit over many evaluations, not the last two: one evaluation on a few hundred
    instructions swings by ±0.01-0.02, about what a row still gains late in training.
    """
    end = max(mean)
    late = [(i, v) for i, v in mean.items() if i >= end * (1 - LATE_FRACTION)]
    if len(late) < 3:
        return None
    iterations, values = np.array(late, dtype=np.float64).T
    return float(np.polyfit(iterations, values, 1)[0] * 1000)


def curve_table(runs: Path, rows: Sequence[TrainedRow], seeds: Sequence[int], every: int = 1000) -> list[str]:
    """training.png in numbers: each row's mean selecting-split SR every ``every`` iterations, and its best checkpoints.

    With the late slope (:func:`_late_slope`): near zero, the row is at its plateau.
    """
    table = {row.name: training_curves(runs, row, seeds) for row in rows}
    table = {name: curves for name, curves in table.items() if curves}
    if not table:
        return []
    means = {name: _mean_by_iteration(curves) for name, curves in table.items()}
    last = max(max(m) for m in means.values())
    marks = list(range(every, last + 1, every))
    if len(marks) < 2:  # a short run: every logged iteration
        marks = sorted({i for m in means.values() for i in m})
        every = 0
    split = next(iter(table.values()))[0].split
    spacing = f"every {every} iterations" if every else "at every logged iteration"
    lines = [
        "",
        f"Training curves in numbers: mean {split} SR over the seeds (what selects best.pt), {spacing}; "
        "late slope = least-squares slope of the mean over the last quarter of the iterations, per 1000:",
        "",
    ]
    lines += ["| row | " + " | ".join(map(str, marks)) + " | late slope | best at (per seed) |"]
    lines += ["|---|" + "---:|" * (len(marks) + 1) + "---|"]
    for name, curves in table.items():
        mean = means[name]
        cells = [f"{mean[m]:.3f}" if m in mean else "" for m in marks]
        slope = _late_slope(mean)
        best = ", ".join(f"{c.best[0]} ({c.best[1]:.3f})" if c.best else "-" for c in curves)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {'' if slope is None else f'{slope:+.4f}'} | {best} |")
    return lines


def format_tables(
    results: Mapping[str, Mapping],
    iterations: int,
    seeds: Sequence[int],
    decoding: Decoding = DEFAULT_DECODING,
    splits: Sequence[str] = SPLITS,
    evaluated: Sequence[tuple[str, str, str]] = EVALUATED,
) -> str:

    names = [n for n in ("random", "oracle") if n in results] + [n for n, _, _ in evaluated]
    spread = len(seeds) > 1
    lines = [
        f"Compact preset, {iterations} training iterations (batch 64), {len(seeds)} seed(s) "
        f"({', '.join(map(str, seeds))}); greedy decoding unless the row says otherwise; "
        + ("mean ± standard deviation over seeds; " if spread else "")
        + f"{decoding.describe()}; "
        + "random is one run of graph_sim's random agent"
        + ("; oracle follows the shortest path." if "oracle" in results else "."),
        "",
    ]
    head = "| row | " + " | ".join(f"{s} {c}" for s in splits for c in ("NE", "SR", "OSR", "SPL", "nDTW")) + " |"
    lines += [head, "|---|" + "---:|" * (len(splits) * len(TABLE_COLUMNS))]

    def cell(row: Mapping, std: Mapping | None, key: str, digits: int) -> str:
        text = f"{row[key]:.{digits}f}"
        return f"{text} ± {std[key]:.{digits}f}" if std is not None and spread else text

    for name in names:
        cells = []
        for split in splits:
            entry = results[name][split]
            row, std = entry["final"], entry.get("final_std")
            cells += [cell(row, std, "nav_error", 2)] + [cell(row, std, c, 3) for c in TABLE_COLUMNS[1:]]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Leaderboard-style trajectories (every traversed viewpoint logged; final path last):",
        "",
        "| row | split | NE | SR | OSR | SPL | TL |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    searches = ("+ progress inference (text rule)", "+ progress inference (rollback)", "beam w/o PM", "beam + PM")
    for name in [n for n in searches if n in names]:
        for split in splits:
            lb = results[name][split]["leaderboard"]
            lines.append(
                f"| {name} | {split} | {lb['nav_error']:.2f} | {lb['success']:.3f} | {lb['oracle_success']:.3f} "
                f"| {lb['spl']:.3f} | {lb['length']:.1f} |"
            )
    return "\n".join(lines + significance_tables(results, names, splits) + failure_table(results, names, splits)) + "\n"


def failure_table(results: Mapping[str, Mapping], names: Sequence[str], splits: Sequence[str]) -> list[str]:
    """How each row's failed episodes ended (final paths), summed over seeds: what a monitor should change."""
    from selfmon_ros.agent.monitor import FAILURE_KINDS  # (torch: only once there are results)

    def counted(name: str) -> bool:  # per-seed runs, each with its failures (not random, oracle, older results)
        seeds = [results[name][s].get("per_seed") or [{}] for s in splits]
        return all("failures" in r for rows in seeds for r in rows)

    rows = [n for n in names if counted(n)]
    if not rows:
        return []
    lines = ["", "How the failed episodes end (final paths, summed over seeds; selfmon_ros.agent.monitor.failure):", ""]
    lines += [
        "| row | split | failed | " + " | ".join(FAILURE_KINDS) + " |",
        "|---|---|---:|" + "---:|" * len(FAILURE_KINDS),
    ]
    for name in rows:
        for split in splits:
            counts = [sum(r["failures"][kind] for r in results[name][split]["per_seed"]) for kind in FAILURE_KINDS]
            total = sum(counts)
            cells = [f"{c} ({c / total:.0%})" if total else "0" for c in counts]
            lines.append(f"| {name} | {split} | {total} | " + " | ".join(cells) + " |")
    return lines


def significance_tables(results: Mapping[str, Mapping], names: Sequence[str], splits: Sequence[str]) -> list[str]:
    """SR and SPL with 95% intervals over seeds, and the paper's row-to-row claims under a paired bootstrap."""
    seeded = [n for n in names if all("per_seed" in results[n][s] for s in splits)]
    lines = ["", "SR and SPL (final paths), mean over seeds [95% t interval over seeds; - with one seed]:", ""]
    lines += ["| row | " + " | ".join(f"{s} {c}" for s in splits for c in ("SR", "SPL")) + " |"]
    lines += ["|---|" + "---:|" * (2 * len(splits))]
    for name in seeded:
        cells = []
        for split in splits:
            for key in ("success", "spl"):
                values = [r["final"][key] for r in results[name][split]["per_seed"]]
                interval = significance.seed_interval(values)
                spread = "" if interval is None else f" [{interval.low:.3f}, {interval.high:.3f}]"
                cells.append(f"{np.mean(values):.3f}{spread}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    pairs = [(a, b) for a, b in CLAIMS if a in seeded and b in seeded]
    if not pairs:
        return lines
    lines += [
        "",
        f"The paper's claims, row against row: mean difference over episodes pooled over seeds, 95% paired "
        f"bootstrap interval ({significance.BOOTSTRAP_RESAMPLES} resamples); real = the interval excludes 0:",
        "",
        "| claim | split | ΔSR | real | ΔSPL | real |",
        "|---|---|---:|---|---:|---|",
    ]
    for before, after in pairs:
        lines += _delta_rows(results, before, after, ">", splits)
    adjacent = [(a, b) for a, b in zip(seeded, seeded[1:], strict=False) if (a, b) not in CLAIMS]
    if adjacent:
        lines += ["", "The remaining adjacent pairs of rows, the same test (no ordering claimed):", ""]
        lines += ["| pair | split | ΔSR | real | ΔSPL | real |", "|---|---|---:|---|---:|---|"]
        for before, after in adjacent:
            lines += _delta_rows(results, before, after, "vs", splits)
    return lines


def _delta_rows(
    results: Mapping[str, Mapping], before: str, after: str, relation: str, splits: Sequence[str]
) -> list[str]:
    """One table line per split: ``after`` minus ``before``, paired over episodes pooled over seeds."""
    lines = []
    for split in splits:
        cells = significance.delta_cells(results[before][split]["per_seed"], results[after][split]["per_seed"])
        lines.append(f"| {after} {relation} {before} | {split} | " + " | ".join(cells) + " |")
    return lines


def plot_figures(records: Sequence[tuple[str, bool, list[dict]]], out: Path, split: str = "val_unseen") -> None:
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

    def save(fig, ax, ylabel: str, title: str, name: str) -> None:
        ax.set_xlabel("decoding step")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title} (full agent, {split})")
        fig.tight_layout()
        fig.savefig(out / name, dpi=120)
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 4))
    ax.imshow(heat, aspect="auto", origin="lower", extent=(0.5, max_steps + 0.5, 0, 1), cmap="viridis")
    save(fig, ax, "position in instruction (0 = first word)", "Textual attention over time", "attention.png")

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
    ax.legend()
    save(fig, ax, "progress monitor output", "Progress estimates", "progress.png")


def write_figures(results: dict, out: Path) -> bool:
    """Fig. 3 and 4 of the full agent's greedy seed-0 run, taken out of ``results``; False if it was not run."""
    records, split = results.pop("_records", None), results.pop("_figure_split", None)
    if records is None:
        return False
    plot_figures(records, out, split)
    return True


@dataclass(frozen=True)
class SavedResults:
    """An ablation's ``results.json`` as read back: what its tables need."""

    path: Path
    results: dict
    iterations: int
    seeds: list[int]
    decoding: Decoding
    runs: dict  # run name -> its cost, "iterations" included (absent from very early files)

    @property
    def names(self) -> list[str]:
        return [n for n, _, _ in EVALUATED if n in self.results]

    @property
    def splits(self) -> tuple[str, ...]:
        return tuple(self.results[self.names[0]])


def read_saved_results(path: Path, decoding: Decoding = DEFAULT_DECODING) -> SavedResults:
    """A results.json checked for what the tables read; ``decoding`` stands in where none was recorded."""
    try:
        saved = json.loads(path.read_text())
        results, iterations, seeds = saved["results"], saved["iterations"], saved["seeds"]
        names = [n for n, _, _ in EVALUATED if n in results]
        splits = tuple(results[names[0]]) if names else ()
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not an ablation's results.json ({error!r})") from None
    if not names or not splits:
        raise ValueError(f"{path}: no ablation row in 'results' (rows are {[n for n, _, _ in EVALUATED]})")
    if "decoding" in saved:
        try:
            decoding = Decoding(**saved["decoding"])
        except TypeError as error:  # not a mapping, or other keys than Decoding's
            raise ValueError(f"{path}: 'decoding' is not {list(asdict(decoding))} ({error})") from None
    return SavedResults(path, results, iterations, list(seeds), decoding, dict(saved.get("runs") or {}))


def _trained_iterations(saved: SavedResults, run: str) -> tuple[int, ...] | None:
    """Iterations of each seed's run of ``run`` (None where the file does not record them)."""
    counts = [saved.runs.get(run_name(run, seed), {}).get("iterations") for seed in saved.seeds]
    return None if None in counts else tuple(counts)


def pool_results(saved: Sequence[SavedResults]) -> tuple[dict, list[str], list[str]]:
    """Rows trained alike in every run, their per-seed results joined in file order.

    Joined lists pair up across rows (file by file, seed by seed), so
    :func:`significance_tables` judges each claim over every training at once. A row is
    pooled only where every file holds it per seed on every shared split and trained its
    runs for the same iterations; the others are named with the reason. Returns the
    pooled results, the splits and those notes.
    """
    decodings = {s.decoding for s in saved}
    if len(decodings) > 1:
        raise ValueError(
            "the runs decoded differently: " + "; ".join(f"{s.path}: {s.decoding.describe()}" for s in saved)
        )
    splits = [split for split in saved[0].splits if all(split in s.splits for s in saved)]
    if not splits:
        raise ValueError("the results files share no evaluation split: " + ", ".join(str(s.path) for s in saved))
    pooled: dict[str, dict] = {}
    notes = []
    for name, run, _ in EVALUATED:
        if not all(all("per_seed" in s.results.get(name, {}).get(x, {}) for x in splits) for s in saved):
            if any(name in s.results for s in saved):
                notes.append(f"{name}: not evaluated per seed on {', '.join(splits)} in every file")
            continue
        trained = [_trained_iterations(s, run) for s in saved]
        if None in trained or len({i for t in trained for i in t}) > 1:  # every seed of every run alike
            shown = ", ".join(
                f"{s.path}: {'not recorded' if t is None else t}" for s, t in zip(saved, trained, strict=True)
            )
            notes.append(f"{name}: not trained alike (iterations per seed: {shown})")
            continue
        pooled[name] = {x: {"per_seed": [r for s in saved for r in s.results[name][x]["per_seed"]]} for x in splits}
    return pooled, splits, notes


def format_pooled(saved: Sequence[SavedResults]) -> str:
    """The claims and failure tables over several runs of one protocol, pooled (:func:`pool_results`)."""
    pooled, splits, notes = pool_results(saved)
    if not pooled:
        raise ValueError("no row is trained alike and evaluated per seed in every file: " + "; ".join(notes))
    sources = "; ".join(f"{s.path} (seeds {', '.join(map(str, s.seeds))})" for s in saved)
    trainings = len(next(iter(pooled.values()))[splits[0]]["per_seed"])
    lines = [
        f"{len(saved)} runs of one protocol pooled, {trainings} trainings per row: {sources}; "
        f"{saved[0].decoding.describe()}. Each training counts as one seed below; pairs are (training, episode)."
    ]
    names = list(pooled)
    lines += significance_tables(pooled, names, splits) + failure_table(pooled, names, splits)
    if notes:
        lines += ["", "Not pooled:", ""] + [f"- {note}" for note in notes]
    return "\n".join(lines) + "\n"
