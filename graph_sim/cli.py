"""``python -m graph_sim`` / ``graph_sim``: generate, inspect and score navigation datasets.

    graph_sim generate [--out DIR] [--seed N] [--scale X] [--dim D] [--difficulty default|hard] [--if-absent]
    graph_sim stats    [--dataset DIR | --connectivity DIR --episodes FILE ...] [--features TSV] [--per-scan]
    graph_sim random   [dataset options] --out SUBMISSION.json [--seed N]
    graph_sim oracle   [dataset options] --out SUBMISSION.json
    graph_sim eval     SUBMISSION.json [dataset options] [--per-episode FILE.json]
    graph_sim holdout  EPISODES.json (--paths N | --scans N) --out-dir DIR [--seed N]

Dataset options: ``--dataset DIR --split NAME`` or ``--connectivity DIR --episodes FILE...``
(any R2R-format files by path; see :mod:`graph_sim.dataset`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from graph_sim import formats, metrics
from graph_sim.baselines import oracle_submission, random_submission
from graph_sim.command import run_command
from graph_sim.dataset import DatasetPaths, add_dataset_arguments, dataset_from_args, default_dataset_dir
from graph_sim.synthetic.difficulty import DIFFICULTIES
from graph_sim.world import World


def _generate(args: argparse.Namespace) -> int:
    from graph_sim.synthetic.generate import SPLITS, SyntheticConfig, generate, is_generated

    out = args.out if args.out is not None else default_dataset_dir()
    cfg = SyntheticConfig(seed=args.seed, scale=args.scale, dim=args.dim, difficulty=args.difficulty)
    splits = tuple(args.splits) if args.splits else SPLITS
    if args.if_absent and splits == SPLITS and is_generated(out, cfg):
        print(f"synthetic benchmark already present in {out}")
        return 0
    start = time.perf_counter()
    manifest = generate(out, cfg, progress=not args.quiet, splits=splits)
    world = "" if cfg.difficulty == "default" else f" ({cfg.difficulty} world)"
    print(f"wrote {manifest['scans']} houses{world} to {out} in {time.perf_counter() - start:.1f} s")
    for split, count in manifest["episodes"].items():
        print(f"  {split:<11} {count:5d} paths, {manifest['instructions'][split]:6d} instructions")
    return 0


def _stats(args: argparse.Namespace) -> int:
    from graph_sim.stats import check_episodes, check_features, format_features_report, format_report, per_scan_table

    paths = dataset_from_args(args)
    if not args.episodes and not args.split:
        # A dataset directory: every split file beside its graphs. Graphs alone: no episodes.
        if args.connectivity is not None and args.dataset is None:
            episode_files: tuple[Path, ...] = ()
        else:
            root = args.dataset if args.dataset is not None else default_dataset_dir()
            episode_files = tuple(sorted(Path(root).glob("R2R_*.json")))
        paths = DatasetPaths(paths.connectivity, episode_files, paths.features)
    paths.check()
    records = formats.load_connectivity_dir(paths.connectivity)
    world = World.from_records(records)
    loaded = {p: formats.load_episodes(p) for p in paths.episodes}
    files = [check_episodes(world, p, episodes) for p, episodes in loaded.items()]
    print(format_report(world, sum(len(r) for r in records.values()), files, show=args.show))
    if args.per_scan:
        print(per_scan_table(records, world, [e for episodes in loaded.values() for e in episodes]))
    bad = any(f.problems for f in files)
    if args.features is not None:
        # A finding like the episode checks (exit 1), reported after them so the report is whole.
        features = check_features(args.features, world, progress=not args.quiet)
        print(format_features_report(features, show=args.show))
        bad = bad or features.problem is not None
    elif paths.features is not None:
        print(f"features {paths.features.name}: not decoded (name it with --features to check every line)")
    return 1 if bad else 0


def _load(args: argparse.Namespace) -> tuple[list[formats.Episode], World]:
    paths = dataset_from_args(args)
    paths.check()
    episodes = paths.load_episodes()
    return episodes, paths.load_world(episodes)


def _baseline(args: argparse.Namespace) -> int:
    episodes, world = _load(args)
    items = formats.expand_instructions(episodes)
    if args.command == "random":
        trajectories = random_submission(world, items, seed=args.seed)
    else:
        trajectories = oracle_submission(world, items)
    formats.write_submission(args.out, trajectories)
    print(f"wrote {len(trajectories)} {args.command} trajectories to {args.out}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    episodes, world = _load(args)
    submission, items = formats.load_submission(args.submission), formats.expand_instructions(episodes)
    results = metrics.score_walks(submission, items, world, allow_missing=args.allow_missing)
    table = {args.name or Path(args.submission).stem: metrics.aggregate(list(results.values()))}
    print(metrics.format_table(table, columns=metrics.AGGREGATE_TABLE_COLUMNS))
    if args.per_episode:
        Path(args.per_episode).write_text(json.dumps({k: m.as_dict() for k, m in results.items()}, indent=1))
        print(f"wrote {args.per_episode} (metrics of {len(results)} episodes)", file=sys.stderr)
    return 0


def _check_holdout_size(option: str, size: int, available: int, unit: str, episodes: Path) -> None:
    if not 0 < size < available:
        raise ValueError(
            f"{option} must be between 1 and {available - 1} for {episodes} ({available} {unit}), got {size}"
        )


def _holdout(args: argparse.Namespace) -> int:
    """Split an episode file by path (all instructions of a path stay together), or by whole scans."""
    episodes = formats.load_episodes(args.episodes)
    import numpy as np

    rng = np.random.default_rng(args.seed)
    if args.scans is not None:
        scans = sorted({e.scan for e in episodes})
        _check_holdout_size("--scans", args.scans, len(scans), "scans", args.episodes)
        held_scans = set(rng.choice(scans, size=args.scans, replace=False).tolist())
        held = {i for i, e in enumerate(episodes) if e.scan in held_scans}
    else:
        _check_holdout_size("--paths", args.paths, len(episodes), "paths", args.episodes)
        held = set(rng.choice(len(episodes), size=args.paths, replace=False).tolist())
    stem = Path(args.episodes).stem
    args.out_dir.mkdir(parents=True, exist_ok=True)
    outputs = {
        "holdout": [e for i, e in enumerate(episodes) if i in held],
        "rest": [e for i, e in enumerate(episodes) if i not in held],
    }
    for part, chosen in outputs.items():
        path = args.out_dir / f"{stem}_{part}.json"
        formats.write_episodes(path, chosen)
        print(
            f"wrote {path}: {len(chosen)} paths, {sum(len(e.instructions) for e in chosen)} instructions, "
            f"{len({e.scan for e in chosen})} scans"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="graph_sim", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    gen = sub.add_parser("generate", help="generate the synthetic benchmark")
    gen.add_argument(
        "--out", type=Path, help="output directory (default: $SELFMON_DATA_DIR or ~/.cache/selfmon_ros/synthetic)"
    )
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--scale", type=float, default=1.0, help="multiply the number of houses")
    gen.add_argument("--dim", type=int, default=128, help="view feature dimension D")
    gen.add_argument(
        "--difficulty",
        choices=sorted(DIFFICULTIES),
        default="default",
        help="default: the embedded benchmark; hard: noisier instructions, views that decide "
        "(graph_sim.synthetic.difficulty; recorded in dataset.json)",
    )
    splits_help = "write only these splits (identical to the same splits of the full benchmark)"
    gen.add_argument("--splits", nargs="+", metavar="SPLIT", help=splits_help)
    gen.add_argument("--if-absent", action="store_true", help="do nothing if the same benchmark is already there")
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    gen.set_defaults(func=_generate)

    stats = sub.add_parser("stats", help="counts and consistency checks of a dataset")
    add_dataset_arguments(stats, default_split=None)
    stats.add_argument("--per-scan", action="store_true", help="also print viewpoint/edge/episode counts per scan")
    stats.add_argument("--show", type=int, default=5, help="problems listed per file (default 5)")
    stats.add_argument("--quiet", action="store_true", help="no progress bar while --features is decoded")
    stats.set_defaults(func=_stats)

    for name, text in (
        ("random", "the random-walk baseline's submission"),
        ("oracle", "the shortest-path oracle's submission"),
    ):
        p = sub.add_parser(name, help=text)
        add_dataset_arguments(p)
        p.add_argument("--out", type=Path, required=True, help="submission JSON to write")
        if name == "random":
            p.add_argument("--seed", type=int, default=0)
        p.set_defaults(func=_baseline)

    ev = sub.add_parser("eval", help="metrics table for a submission file against a split")
    ev.add_argument("submission", type=Path)
    add_dataset_arguments(ev)
    ev.add_argument("--name", default=None, help="row name in the table (default: the file name)")
    ev.add_argument("--per-episode", type=Path, default=None, help="write per-episode metrics as JSON")
    ev.add_argument("--allow-missing", action="store_true", help="score only the episodes the submission covers")
    ev.set_defaults(func=_eval)

    ho = sub.add_parser("holdout", help="carve a held-out split out of an episode file, by path or by scan")
    ho.add_argument("episodes", type=Path, help="R2R episode file, e.g. R2R_train.json")
    how = ho.add_mutually_exclusive_group(required=True)
    how.add_argument("--paths", type=int, help="how many paths to hold out (a seen-houses split)")
    how.add_argument("--scans", type=int, help="hold out every path of this many scans (an unseen-houses split)")
    ho.add_argument("--out-dir", type=Path, required=True, help="writes <stem>_holdout.json and <stem>_rest.json")
    ho.add_argument("--seed", type=int, default=0)
    ho.set_defaults(func=_holdout)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(f"graph_sim {args.command}", lambda: args.func(args))


if __name__ == "__main__":
    sys.exit(main())
