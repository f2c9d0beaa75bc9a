"""``python -m selfmon_ros.agent``: train an agent, evaluate a checkpoint, export it.

``train`` is :mod:`selfmon_ros.agent.train`'s loop (``torchrun`` for data-parallel);
``eval`` decodes through :func:`selfmon_ros.agent.inference.run_inference` in the chosen
``--mode`` and prints where it wrote each file; ``export`` writes an inference-only copy.
Usage: ``--help`` of each command and README, "The agent".
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from graph_sim import metrics
from graph_sim.command import run_command
from graph_sim.dataset import (
    add_dataset_arguments,
    check_reference_paths,
    dataset_from_args,
    default_dataset_dir,
    named_episode_files,
    resolve_dataset,
)
from graph_sim.features import FEATURE_SOURCES
from selfmon_ros.agent import monitor
from selfmon_ros.agent.checkpoint import load_agent, read_checkpoint, save_checkpoint
from selfmon_ros.agent.config import WEIGHT_PRECISIONS, AgentConfig, parse_overrides
from selfmon_ros.agent.data import (
    NavigationData,
    TrainingData,
    check_feature_width,
    default_selection_split,
    load_navigation_data,
)
from selfmon_ros.agent.decoding import GREEDY, MODES, PROGRESS, ROLLBACK, ROLLBACK_WIDTH
from selfmon_ros.agent.device_greedy import resolve_on_device
from selfmon_ros.agent.distributed import Distributed, resolve_device
from selfmon_ros.agent.folded import check_precision
from selfmon_ros.agent.inference import run_inference, write_outputs
from selfmon_ros.agent.runlog import LOGGED_METRICS
from selfmon_ros.agent.train import EVAL_BATCH_SIZE, LAST_CHECKPOINT, train


def _train(args: argparse.Namespace) -> int:
    resume = None
    if args.resume:
        if args.preset is not None or args.config is not None:
            raise ValueError("--resume takes the config from the checkpoint; only --set may change it")
        resume = read_checkpoint(args.out / LAST_CHECKPOINT)
        cfg = resume.config.replace(**parse_overrides(args.overrides)) if args.overrides else resume.config
    else:
        if args.preset is None and args.config is None:
            raise ValueError("choose a config: --preset NAME and/or --config FILE")
        cfg = AgentConfig.from_cli(args)
    if args.device is not None:
        cfg = cfg.replace(device=args.device)
    data = training_data(args, cfg)
    result = train(cfg, data, args.out, resume=resume, progress=not args.quiet, on_device=args.on_device)
    if result.history:
        best = result.best
        print(
            f"trained {result.iteration} iterations; best {best['split']} SR {best['metrics']['success']:.3f} "
            f"SPL {best['metrics']['spl']:.3f} at iteration {best['iteration']} ({args.out})"
        )
    return 0


def training_data(args: argparse.Namespace, cfg: AgentConfig) -> TrainingData:
    """A dataset directory (R2R layout), or graphs + episode files + features named by path."""
    needed = {
        "--connectivity": args.connectivity,
        "--train-episodes": args.train_episodes,
        "--val-episodes": args.val_episodes,
    }
    if not any(needed.values()):
        if args.features is not None:
            raise ValueError("--features goes with --connectivity/--train-episodes; a --dataset reads its features.tsv")
        root = args.dataset if args.dataset is not None else default_dataset_dir()
        return TrainingData.from_dataset_dir(root, args.feature_source or cfg.view_features, args.select)
    missing = [flag for flag, value in needed.items() if not value]
    if missing:
        raise ValueError(f"training data by path needs {', '.join(missing)} as well")
    if args.dataset is not None:
        raise ValueError("give either --dataset or --connectivity/--train-episodes/--val-episodes, not both")
    validation = named_episode_files(args.val_episodes)
    by_path = resolve_dataset(
        connectivity=args.connectivity, features=args.features, feature_source=args.feature_source
    )
    features = by_path.feature_spec(cfg.view_features)
    select = args.select or default_selection_split(list(validation))
    return TrainingData(args.connectivity, tuple(args.train_episodes), validation, features, select)


def check_eval_paths(data: NavigationData, split_files: Mapping[str, Sequence[Path]]) -> None:
    """Every split's reference paths against the graphs, before any decoding, naming file, record and field.

    Corrupt feature lines need no pass of their own: loading the data decodes every panorama
    and reports a bad line the same way.
    """
    for split, files in split_files.items():
        check_reference_paths(data.world, data.splits[split], ", ".join(str(f) for f in files))


def _eval(args: argparse.Namespace) -> int:
    paths = dataset_from_args(args)
    device = resolve_device(args.device, Distributed())
    model, checkpoint = load_agent(args.checkpoint, device)
    cfg = checkpoint.config
    if args.weight_precision is not None:
        cfg = cfg.replace(weight_precision=args.weight_precision)
    try:
        check_precision(device, cfg.weight_precision)
    except ValueError as error:
        raise ValueError(f"--weight-precision: {error}") from None
    split_files = named_episode_files([str(p) for p in paths.episodes])
    data = load_navigation_data(paths.connectivity, split_files, paths.feature_spec(cfg.view_features))
    check_eval_paths(data, split_files)
    check_feature_width(cfg, data)
    if args.beam_size is not None:
        cfg = cfg.replace(beam_size=args.beam_size)
    if args.beam_early_stop is not None:
        cfg = cfg.replace(beam_early_stop=args.beam_early_stop)
    if args.monitor and not model.has_progress_monitor:
        raise ValueError(f"--monitor: checkpoint {args.checkpoint} has no progress monitor (arch {cfg.arch})")
    try:
        on_device = resolve_on_device(args.on_device, device, args.mode, cfg.weight_precision)
    except ValueError as error:
        raise ValueError(f"--on-device: {error}") from None
    rows, quality, searches = {}, {}, {}
    for split, episodes in data.splits.items():
        result = run_inference(
            model,
            checkpoint.vocab,
            data.world,
            data.feature,
            episodes,
            args.mode,
            cfg,
            args.batch_size,
            args.max_backtracks,
            progress_margin=args.progress_margin,
            rollback_width=args.rollback_width,
            on_device=on_device,
        )
        for path in write_outputs(result, args.out / split).values():
            print(f"wrote {path}", file=sys.stderr)
        rows[split] = data.score(split, result.final_trajectories())
        if args.mode in (PROGRESS, ROLLBACK):
            walked_back = sum(e.backtracks for e in result.episodes)
            rolled_back = f", {sum(e.rollbacks for e in result.episodes)} rollbacks" if args.mode == ROLLBACK else ""
            searches[split] = f"{split}: {walked_back} walk-backs{rolled_back} in {len(result.episodes)} episodes"
        if args.monitor:
            quality[split] = monitor.monitor_quality(result, data.world, episodes, cfg.progress_radius)
    search = {
        GREEDY: "",
        "progress": f", max_backtracks {cfg.max_steps if args.max_backtracks is None else args.max_backtracks}"
        f", progress margin {args.progress_margin:g}",
        "beam": f", beam size {cfg.beam_size}" + (", early stop" if cfg.beam_early_stop else ""),
        ROLLBACK: f", width {args.rollback_width}",
    }[args.mode]
    described = f"{args.mode}{search}, {cfg.weight_precision} weights" + (", on the device" if on_device else "")
    print(f"checkpoint {args.checkpoint} (iteration {checkpoint.iteration}, arch {cfg.arch}); {described}")
    print(metrics.format_table(rows, LOGGED_METRICS))
    for line in searches.values():
        print(line)
    metrics_path = args.out / "metrics.json"
    metrics_path.write_text(json.dumps(rows, indent=1) + "\n")
    print(f"wrote {metrics_path} (metrics of the final paths)", file=sys.stderr)
    if args.monitor:
        _report_monitor(quality, args.out)
    return 0


def _report_monitor(quality: dict[str, dict], out: Path) -> None:
    """``eval --monitor``: the monitor's figures per split, printed and written beside the metrics."""
    print("| split | steps | Pearson r | Spearman rho | mean abs error | fall -> moved away, AUROC | failures |")
    print("|---|---:|---:|---:|---:|---:|---|")
    for split, q in quality.items():
        auroc = "-" if q["fall_predicts_away_auroc"] is None else f"{q['fall_predicts_away_auroc']:.3f}"
        failures = ", ".join(f"{kind} {count}" for kind, count in q["failures"].items())
        print(
            f"| {split} | {q['steps']} | {q['pearson']:.3f} | {q['spearman']:.3f} | {q['mean_absolute_error']:.3f} "
            f"| {auroc} ({q['moves_away']} of {q['moves']} moves away) | {failures} |"
        )
    path = out / "monitor.json"
    path.write_text(json.dumps(quality, indent=1) + "\n")
    monitor.plot_calibration(quality, out / "calibration.png")
    print(f"wrote {path} and {out / 'calibration.png'} (the progress monitor's quality)", file=sys.stderr)


def _export(args: argparse.Namespace) -> int:
    """Keep what inference needs (config, vocabulary, weights, best metrics), drop the optimizer."""
    model, checkpoint = load_agent(args.checkpoint)
    save_checkpoint(args.out, checkpoint.config, checkpoint.vocab, model, checkpoint.iteration, best=checkpoint.best)
    print(
        f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB) from {args.checkpoint} "
        f"(iteration {checkpoint.iteration})"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m selfmon_ros.agent", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    tr = sub.add_parser("train", help="train an agent (torchrun for several processes)")
    AgentConfig.add_cli_arguments(tr)
    data = tr.add_argument_group("training data (a dataset directory, or files by path)")
    data.add_argument(
        "--dataset",
        type=Path,
        help="dataset directory in the R2R layout: R2R_train.json for training, R2R_val_seen/"
        "R2R_val_unseen.json for validation (default: the synthetic benchmark, $SELFMON_DATA_DIR)",
    )
    data.add_argument("--connectivity", type=Path, help="connectivity directory")
    data.add_argument("--train-episodes", nargs="+", type=Path, metavar="FILE", help="R2R episode file(s) to train on")
    data.add_argument(
        "--val-episodes",
        nargs="+",
        metavar="[NAME=]FILE",
        help="validation episode file(s); NAME defaults to the file's split name (R2R_val_seen.json -> val_seen)",
    )
    data.add_argument("--features", type=Path, help="view features TSV (tsv / synthetic sources)")
    data.add_argument(
        "--feature-source",
        choices=FEATURE_SOURCES,
        help="where view features come from (default: the config's view_features)",
    )
    data.add_argument(
        "--select", metavar="NAME", help="validation split that selects best.pt (default: val_unseen, else val_seen)"
    )
    tr.add_argument("--out", type=Path, required=True, help="directory for checkpoints and logs")
    tr.add_argument("--resume", action="store_true", help=f"continue from OUT/{LAST_CHECKPOINT}")
    tr.add_argument("--device", help="cpu or cuda (same as --set device=...)")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    rollout_help = "roll the batches out with the world on the model's device, no read back per step (default: on cuda)"
    tr.add_argument("--on-device", action=argparse.BooleanOptionalAction, help=rollout_help)
    tr.set_defaults(func=_train)

    ev = sub.add_parser("eval", help="decode a checkpoint on episode files: submissions, decision records, metrics")
    ev.add_argument("checkpoint", type=Path)
    add_dataset_arguments(ev)
    ev.add_argument(
        "--out",
        type=Path,
        required=True,
        help="directory: OUT/<split>/<mode>_submission.json, _final.json, _records.jsonl and OUT/metrics.json",
    )
    mode_help = (
        "greedy | progress (inference, the text's rule) | beam (search) | rollback (the released code's inference)"
    )
    ev.add_argument("--mode", choices=MODES, default=GREEDY, help=mode_help)
    ev.add_argument("--beam-size", type=int, help="beam width (default: the checkpoint's beam_size)")
    early_help = "beam: stop expanding beams that can no longer beat a finished one (default: the checkpoint's)"
    ev.add_argument("--beam-early-stop", action=argparse.BooleanOptionalAction, help=early_help)
    ev.add_argument("--max-backtracks", type=int, help="progress inference: walk-backs (default: max_steps)")
    margin_help = "progress inference: walk back only when the estimate falls by more than this (default 0: any fall)"
    ev.add_argument("--progress-margin", type=float, default=0.0, help=margin_help)
    width_help = f"rollback: candidates per viewpoint (default {ROLLBACK_WIDTH}, the released code's beam size)"
    ev.add_argument("--rollback-width", type=int, default=ROLLBACK_WIDTH, help=width_help)
    precision_help = "how inference stores weights: float32, or float16 / int8 (CPU; faster, rounded)"
    ev.add_argument(
        "--weight-precision", choices=WEIGHT_PRECISIONS, help=f"{precision_help}; default: the checkpoint's"
    )
    ev.add_argument("--device", default="cpu", help="cpu or cuda")
    ev.add_argument("--batch-size", type=int, default=EVAL_BATCH_SIZE, help="instructions decoded together")
    on_device_help = "greedy: keep the world on the model's device, no read back per step (default: on cuda only)"
    ev.add_argument("--on-device", action=argparse.BooleanOptionalAction, help=on_device_help)
    monitor_help = "also measure the progress monitor (selfmon_ros/agent/monitor.py): OUT/monitor.json, calibration.png"
    ev.add_argument("--monitor", action="store_true", help=monitor_help)
    ev.set_defaults(func=_eval)

    ex = sub.add_parser("export", help="an inference-only copy of a checkpoint (no optimizer state)")
    ex.add_argument("checkpoint", type=Path)
    ex.add_argument("out", type=Path)
    ex.set_defaults(func=_export)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(f"selfmon_ros.agent {args.command}", lambda: args.func(args))


if __name__ == "__main__":
    sys.exit(main())
