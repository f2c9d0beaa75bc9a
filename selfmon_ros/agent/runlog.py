"""What a training run writes as it goes (phase times, peak memory, log.csv and log.jsonl), and reading it back."""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from graph_sim import metrics

LOG_CSV = "log.csv"
LOG_JSONL = "log.jsonl"
LOGGED_METRICS = metrics.AGGREGATE_TABLE_COLUMNS  # log.csv: these per split, after TRAIN_COLUMNS
TRAIN_COLUMNS = (  # log.csv's columns before the per-split metrics
    "iteration elapsed_s iterations_per_s loss cross_entropy progress_mse teacher_accuracy steps_per_episode "
    "env_s batching_s model_s eval_s max_rss_mb best"
).split()


@dataclass
class Stopwatch:
    """Seconds accumulated per phase (a training iteration's: 'env', 'batching', 'model')."""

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


def peak_memory_mb() -> float:
    """This process's peak resident memory so far (Linux reports kilobytes)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def csv_columns(splits: Sequence[str]) -> list[str]:
    return TRAIN_COLUMNS + [f"{split}_{name}" for split in splits for name in LOGGED_METRICS]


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


def read_log(run_dir: Path) -> list[dict[str, Any]]:
    """A run's log.jsonl, one record per evaluation (empty when the run has none yet)."""
    path = run_dir / LOG_JSONL
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def training_seconds(records: Sequence[dict[str, Any]]) -> float:
    """Wall seconds of a run over all its sessions.

    A log's ``elapsed_s`` counts from the start of the process that wrote it, so it starts
    again at each ``--resume``: a fall marks a new session, whose time is added to the
    sessions before it.
    """
    total = previous = 0.0
    for record in records:
        if record["elapsed_s"] < previous:
            total += previous
        previous = record["elapsed_s"]
    return total + previous
