"""Which differences between ablation rows are real: intervals over seeds, paired bootstrap over episodes.

Two rows of a table are decoded on the same episodes, so their difference is judged on
pairs: resample the (seed, episode) pairs with replacement and take the spread of the mean
difference (Efron & Tibshirani's percentile interval). Seed-to-seed spread of a row's own
mean is a Student t interval over the seeds' means.

``python -m selfmon_ros.agent.significance BEFORE.json AFTER.json`` compares the same rows of
two ablation runs (e.g. one setting against another) under the same bootstrap.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from graph_sim.command import run_command

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0


@dataclass(frozen=True)
class Interval:
    estimate: float
    low: float
    high: float

    @property
    def excludes_zero(self) -> bool:
        return self.low > 0.0 or self.high < 0.0

    def text(self, digits: int = 3, signed: bool = False) -> str:
        sign = "+" if signed else ""
        return f"{self.estimate:{sign}.{digits}f} [{self.low:{sign}.{digits}f}, {self.high:{sign}.{digits}f}]"


def seed_interval(values: Sequence[float], confidence: float = CONFIDENCE) -> Interval | None:
    """Mean over seeds with its t interval; None with fewer than two seeds (no spread to measure)."""
    data = np.asarray(values, dtype=np.float64)
    if data.size < 2:
        return None
    mean, half = float(data.mean()), 0.0
    spread = float(data.std(ddof=1))
    if spread > 0.0:
        half = float(stats.t.ppf(0.5 + confidence / 2, data.size - 1) * spread / np.sqrt(data.size))
    return Interval(mean, mean - half, mean + half)


def paired_bootstrap(
    before: Sequence[float],
    after: Sequence[float],
    resamples: int = BOOTSTRAP_RESAMPLES,
    confidence: float = CONFIDENCE,
    seed: int = BOOTSTRAP_SEED,
) -> Interval:
    """``mean(after - before)`` with its percentile interval over ``resamples`` resamplings of the pairs."""
    a, b = np.asarray(before, dtype=np.float64), np.asarray(after, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or not a.size:
        raise ValueError(f"paired samples must be two equal, non-empty vectors, got {a.shape} and {b.shape}")
    delta = b - a
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    for start in range(0, resamples, 1000):  # in blocks: memory stays at 1000 x pairs
        count = min(1000, resamples - start)
        means[start : start + count] = delta[rng.integers(0, delta.size, size=(count, delta.size))].mean(axis=1)
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(means, [tail, 100 - tail])
    return Interval(float(delta.mean()), float(low), float(high))


def paired_values(
    before: Sequence[Mapping[str, Sequence[float]]], after: Sequence[Mapping[str, Sequence[float]]], column: int
) -> tuple[list[float], list[float]]:
    """Per-episode values of two rows, pooled over seeds, paired by (seed, instr_id).

    Each row holds one ``{instr_id: [success, spl]}`` mapping per seed, seeds in the same order.
    """
    if len(before) != len(after):
        raise ValueError(f"rows evaluated on {len(before)} and {len(after)} seeds")
    a, b = [], []
    for seed_before, seed_after in zip(before, after, strict=True):
        if seed_before.keys() != seed_after.keys():
            raise ValueError("rows evaluated on different episodes")
        for instr_id in sorted(seed_before):
            a.append(float(seed_before[instr_id][column]))
            b.append(float(seed_after[instr_id][column]))
    return a, b


def delta_cells(before: Sequence[Mapping], after: Sequence[Mapping]) -> list[str]:
    """``[ΔSR, real, ΔSPL, real]`` table cells of two rows' per-seed results (``per_episode`` each)."""
    rows = [[r["per_episode"] for r in seeds] for seeds in (before, after)]
    cells = []
    for column in (0, 1):
        delta = paired_bootstrap(*paired_values(*rows, column))
        cells += [delta.text(signed=True), "yes" if delta.excludes_zero else "no"]
    return cells


def compare_results(
    before: Mapping, after: Mapping, rows: Sequence[str] | None = None, against: str | None = None
) -> list[str]:
    """A table of ΔSR and ΔSPL (after − before) for every row and split both ablation results hold per seed.

    With ``against``, every row of ``after`` is compared with that one row of ``before`` (a
    changed full agent against the reference's co-grounding row, say).
    """
    if against is not None and against not in before["results"]:
        raise ValueError(f"--against {against!r}: no such row in the reference (rows: {', '.join(before['results'])})")
    shared = [
        n for n in after["results"] if (against is not None or n in before["results"]) and (rows is None or n in rows)
    ]
    lines = ["| row | split | before SR | after SR | ΔSR | real | ΔSPL | real |"]
    lines.append("|---|---|---:|---:|---:|---|---:|---|")
    for name in shared:
        label = name if against is None else f"{name} vs {against}"
        for split, evaluated in after["results"][name].items():
            earlier = before["results"][against or name].get(split, {})
            if "per_seed" not in evaluated or "per_seed" not in earlier:
                continue
            rates = [np.mean([r["final"]["success"] for r in e["per_seed"]]) for e in (earlier, evaluated)]
            cells = delta_cells(earlier["per_seed"], evaluated["per_seed"])
            lines.append(f"| {label} | {split} | {rates[0]:.3f} | {rates[1]:.3f} | " + " | ".join(cells) + " |")
    if len(lines) == 2:
        raise ValueError("the two results share no row evaluated per seed on the same split")
    return lines


def _read_results(path: Path) -> dict:
    try:
        results = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not JSON ({error})") from None
    if not isinstance(results, dict) or not isinstance(results.get("results"), dict):
        raise ValueError(f"{path}: no 'results' mapping (not an ablation results.json)")
    return results


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Compare the same rows of two ablation results.json files.")
    parser.add_argument("before", type=Path, help="results.json of the reference run")
    parser.add_argument("after", type=Path, help="results.json of the changed run")
    parser.add_argument("--rows", nargs="+", help="only these rows (default: every row both hold)")
    parser.add_argument(
        "--against", metavar="ROW", help="compare every row of AFTER with this row of BEFORE (default: the same row)"
    )
    args = parser.parse_args(argv)

    def body() -> None:
        before, after = _read_results(args.before), _read_results(args.after)
        print(f"after = {args.after}, before = {args.before}; 95% paired bootstrap over episodes pooled over seeds")
        print("\n".join(compare_results(before, after, args.rows, args.against)))

    return run_command("selfmon_ros.agent.significance", body)


if __name__ == "__main__":
    sys.exit(main())
