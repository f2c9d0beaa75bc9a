"""``evaluate``: the sim and the agent as ROS 2 processes, every topic recorded, the metrics table.

A live run starts both nodes under :mod:`selfmon_ros.supervisor` (the part a launch file
plays) with the parameters of :mod:`selfmon_ros.run_setup` on a free loopback domain
(:mod:`selfmon_ros.ros_env`), records every topic as the CDR bytes it arrived as
(:mod:`selfmon_ros.recorder`, :mod:`selfmon_ros.bag`) and prints graph_sim's metrics of the
sim's ``/episode_result`` figures (:mod:`selfmon_ros.scoring`). ``--from-bag`` recomputes
them from the recording alone, from the trajectories the sim accepted (its own record: a
refused or stale choice never enters them). Options, deadline and exit statuses: README,
"Evaluating over ROS"; the failure rule: msg_docs/episode_result.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path
from typing import Any

from graph_sim import dataset, formats
from graph_sim.command import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, USAGE_ERRORS, run_command
from graph_sim.formats import FormatError, InstructionEpisode
from graph_sim.world import World
from selfmon_ros import episode_messages, messages, run_setup, scoring
from selfmon_ros.agent.config import WEIGHT_PRECISIONS
from selfmon_ros.agent.modes import ROLLBACK_WIDTH, WALK_MODES
from selfmon_ros.bag import TOPIC_TYPES, BagContents, BagError, BagWriter, read_bag, typestore
from selfmon_ros.recorder import DomainInUse, NoFreeDomain, Recording, free_domain_recording
from selfmon_ros.ros_env import apply_loopback_env, derived_domain_id, loopback_env
from selfmon_ros.supervisor import DEADLINE_GRACE_S, ChildConfigError, RunError, StopRequest, Supervisor

PROG = "evaluate"
MODES = WALK_MODES  # the agent node's (beam search needs the whole world)
DEFAULT_BAG_DIR = Path("evaluation_bags")
DEFAULT_CONCURRENT_EPISODES = 1  # measured in bench/bench_ros.py --concurrent-episodes
PEERS_GONE_S = 2.0  # how long the recorder waits, at the end, to no longer hear the nodes that left

EXIT_CONFIG_ERROR = EXIT_USAGE


# -- live run -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _RunInputs:
    """What a live run checks before any node starts."""

    limits: run_setup.CheckpointLimits
    paths: dataset.DatasetPaths
    selection: run_setup.Selection
    world: World


def _run_inputs(args: argparse.Namespace) -> _RunInputs:
    limits = run_setup.checkpoint_limits(args)
    paths = run_setup.resolve_features(dataset.dataset_from_args(args), limits.view_features, args.features)
    run_setup.check_view_width(paths, limits.view_dim, limits.view_features)
    selection = run_setup.select_episodes(paths, args.instr_ids, args.max_episodes)
    world = paths.load_world(selection.selected)
    dataset.check_reference_paths(world, selection.selected, ", ".join(str(p) for p in paths.episodes))
    typestore()  # the bag's message definitions, loaded while the domain is probed
    return _RunInputs(limits, paths, selection, world)


def _node_parameters(
    args: argparse.Namespace, inputs: _RunInputs, seen: set[str]
) -> Callable[[str, int], dict[str, Any]]:
    """The parameters of node ``name`` at its ``restarts``-th restart."""
    limits, selection = inputs.limits, inputs.selection

    def parameters(name: str, restarts: int) -> dict[str, Any]:
        if name == "agent":
            return run_setup.agent_parameters(args, limits.path)
        # a restarted sim runs the episodes without a result yet
        remaining = [e.instr_id for e in selection.selected if e.instr_id not in seen] if restarts else None
        return run_setup.sim_parameters(selection, args, limits.max_steps, limits.view_dim, remaining)

    return parameters


def _inputs_and_domain(
    args: argparse.Namespace, stop: StopRequest, on_inputs: Callable[[_RunInputs], None]
) -> tuple[_RunInputs, Recording] | int:
    """The run's inputs and a recorder on a free domain, or the exit status that ends the run.

    The inputs (dataset, episodes, the checkpoint's configuration) are read, and given to
    ``on_inputs``, while the recorder listens for a free domain; an error in the inputs is
    reported before one in finding a domain.
    """

    def read() -> _RunInputs:
        inputs = _run_inputs(args)
        on_inputs(inputs)
        return inputs

    recording: Recording | None = None
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="run-inputs") as pool:
        reading = pool.submit(read)
        try:
            recording = free_domain_recording(args.domain_id, stop)
        except (NoFreeDomain, KeyboardInterrupt) as error:
            no_domain = error
        try:
            inputs = reading.result()
        except USAGE_ERRORS as error:
            _say(f"error: {error}")
            inputs = None
        except BaseException:
            if recording is not None:
                recording.close()
            raise
    if recording is not None and (inputs is None or stop.requested):
        recording.close()
    if inputs is None:
        return EXIT_CONFIG_ERROR
    if stop.requested or (recording is None and isinstance(no_domain, KeyboardInterrupt)):
        return EXIT_INTERRUPTED
    if recording is None:
        _say(f"error: {no_domain}")
        return EXIT_CONFIG_ERROR if isinstance(no_domain, DomainInUse) else EXIT_FAILED
    return inputs, recording


def _abandon(supervisor: Supervisor, made_dirs: Sequence[Path], stop: StopRequest) -> None:
    """A run that ends before it begins: its waiting nodes gone, the directories it made and left empty removed."""
    supervisor.abandon()
    for directory in made_dirs:  # the deepest first
        if directory.exists() and not any(directory.iterdir()):
            directory.rmdir()
    stop.restore()


def run_live(args: argparse.Namespace) -> int:
    bag_path = args.bag or DEFAULT_BAG_DIR / f"{args.mode}_{datetime.now():%Y%m%d_%H%M%S}"
    if bag_path.exists():
        _say(f"error: {bag_path} exists already; name a new bag directory with --bag")
        return EXIT_CONFIG_ERROR
    stop = StopRequest()
    log_dir = args.log_dir or bag_path.parent / f"{bag_path.name}_logs"
    made_dirs = [directory for directory in (log_dir, *log_dir.parents) if not directory.exists()]
    log_dir.mkdir(parents=True, exist_ok=True)
    supervisor = Supervisor(log_dir, stop)
    recording: Recording | None = None
    writer: BagWriter | None = None
    try:  # until the nodes are started, anything that ends the run leaves no node and no empty directory
        supervisor.prestart(loopback_env(domain_id=derived_domain_id()))  # they import while a domain is found
        seen: set[str] = set()
        ready = _inputs_and_domain(args, stop, lambda inputs: supervisor.prepare(_node_parameters(args, inputs, seen)))
        if isinstance(ready, int):
            _abandon(supervisor, made_dirs, stop)
            return ready
        inputs, recording = ready
        limits, paths, selection, world = inputs.limits, inputs.paths, inputs.selection, inputs.world
        expected = [e.instr_id for e in selection.selected]
        from tqdm import tqdm

        progress = tqdm(total=len(expected), unit="episode", desc=args.mode, file=sys.stderr, disable=args.quiet)

        def on_episode(result: dict[str, Any]) -> None:
            if result["instr_id"] not in seen:
                seen.add(result["instr_id"])
                progress.update(1)

        domain_id = recording.domain_id
        apply_loopback_env(domain_id)
        environment = loopback_env(domain_id=domain_id)
        bag_path.parent.mkdir(parents=True, exist_ok=True)
        custom = run_setup.bag_metadata(args.mode, limits.path, paths, expected, domain_id)
        # Every step ends within step_timeout, so the sim's own timeouts end every episode before this.
        deadline_s = DEADLINE_GRACE_S + len(expected) * (limits.max_steps + 1) * args.step_timeout
        _say(
            f"{len(expected)} episodes, mode {args.mode}, sim max_steps {limits.max_steps}, {paths.feature_source} "
            f"features, deadline {deadline_s:.0f} s after start-up; recording to {bag_path} "
            f"(logs in {log_dir}, ROS_DOMAIN_ID {domain_id})"
        )
        recorded = {topic: kind for topic, kind in TOPIC_TYPES.items() if topic not in args.exclude_topics}
        writer = BagWriter(bag_path, recorded, custom_data=custom).open()
        recording.record(writer, set(expected), on_episode)
    except BaseException:
        if writer is not None:
            writer.close()
        if recording is not None:
            recording.close()
        _abandon(supervisor, made_dirs, stop)
        raise

    interrupted = False
    failure: RunError | None = None
    try:
        supervisor.start(environment, recording, expected, seen)
        supervisor.run_until_done(time.monotonic() + deadline_s, deadline_s)
    except KeyboardInterrupt:
        interrupted = True
    except RunError as error:  # a ChildConfigError included: exit status 2 below
        failure = error
    finally:
        codes = supervisor.stop_all()  # the nodes leave the domain first, then the recorder
        recording.close(peers_gone_s=PEERS_GONE_S)
        progress.close()
        writer.close()
        stop.restore()
    for name, code in codes.items():
        if code not in (0, -signal.SIGINT) and not interrupted and failure is None:
            _say(f"warning: the {name} exited with code {code} (log: {log_dir / (name + '.log')})")
    if failure is not None:
        _say(f"error: {failure}")
    results = scoring.dataset_results(recording.results, expected)
    counts = f"{sum(writer.counts.values())} messages, {len(results)} of {len(expected)} episodes"
    _say(f"wrote the bag {bag_path}: {counts}{' (interrupted)' if interrupted else ''}")
    if isinstance(failure, ChildConfigError):
        return EXIT_CONFIG_ERROR
    if not results:
        return EXIT_INTERRUPTED if interrupted else EXIT_FAILED
    scored = scoring.score_recorded(results)
    print(scoring.format_table(f"{args.mode} over ROS", scored), end="")
    source = paths.feature_source or ""
    _write_metrics(args, scored, mode=args.mode, bag=str(bag_path), source="live", feature_source=source)
    if args.report is not None:
        try:
            contents = read_bag(bag_path)
        except (BagError, FileNotFoundError) as error:
            _say(f"error: the report: {error}")
            return EXIT_FAILED
        episodes = {e.instr_id: e for e in selection.selected}
        if _write_report(args, contents, results, episodes, world, scored, source) is not None:
            return EXIT_FAILED
    if interrupted:
        return EXIT_INTERRUPTED
    failed = {status: count for status, count in scored.statuses.items() if status in episode_messages.FAILED_STATUSES}
    if failed:
        ended = " or ".join(f"{status} ({count})" for status, count in sorted(failed.items()))
        _say(f"error: {sum(failed.values())} of {len(results)} episodes ended {ended}")
        return EXIT_FAILED
    return EXIT_FAILED if failure is not None else EXIT_OK


def _write_metrics(args: argparse.Namespace, scored: scoring.Scored, **run: Any) -> None:
    """``--metrics-json``, if asked for, and where it went."""
    if args.metrics_json is not None:
        scoring.write_json(args.metrics_json, scored, **run)
        _say(f"wrote {args.metrics_json}")


def _say(message: str) -> None:
    """One line of what the command reports, on stderr (stdout holds the table)."""
    print(f"{PROG}: {message}", file=sys.stderr)


# -- from a bag ---------------------------------------------------------------------------


def run_from_bag(args: argparse.Namespace) -> int:
    try:
        contents = read_bag(args.from_bag)
        results = scoring.results_in_bag(contents)
        recorded = run_setup.recorded_paths(contents.custom_data)
        paths = dataset.dataset_from_args(args) if run_setup.dataset_given(args) or recorded is None else recorded
        # Scoring trajectories reads graphs and episodes only: the run's features need not exist any more.
        dataclasses.replace(paths, features=None).check()
        episodes = {e.instr_id: e for e in formats.expand_instructions(paths.load_episodes())}
        chosen = scoring.dataset_results(results, run_setup.recorded_order(contents, episodes))
        world = paths.load_world([episodes[i] for i in chosen]) if chosen else None
    except (BagError, FormatError, FileNotFoundError, ValueError) as error:
        _say(f"error: {error}")
        return EXIT_CONFIG_ERROR
    if contents.problem:
        _say(f"warning: {contents.problem}")
    expected = contents.custom_data.get(run_setup.CUSTOM_PREFIX + "episodes")
    # The run's feature source, as a label of the figures (an older bag does not record it).
    feature_source = (recorded.feature_source if recorded is not None else None) or args.feature_source or ""
    _say(
        f"{args.from_bag}: {len(chosen)} episode results"
        + (f" of {expected} selected" if expected else "")
        + (f" ({feature_source} features)" if feature_source else "")
        + f" ({len(results) - len(chosen)} other results: free episodes or ids outside {_files(paths)})"
    )
    if world is None:
        _say("error: the bag holds no result of a dataset episode")
        return EXIT_FAILED
    scored, disagreeing = scoring.score_trajectories(chosen, episodes, world)
    if disagreeing:
        differ = f"the recorded metrics of {len(disagreeing)} episodes differ from the recomputed ones"
        _say(f"warning: {differ}, e.g. {disagreeing[:5]}")
    print(scoring.format_table(f"from bag {Path(args.from_bag).name}", scored), end="")
    mode = contents.custom_data.get(run_setup.CUSTOM_PREFIX + "mode", "")
    run = {"bag": str(args.from_bag), "source": "bag", "feature_source": feature_source, "mode": mode}
    _write_metrics(args, scored, **run, complete=contents.complete)
    if args.report is not None:
        return _write_report(args, contents, chosen, episodes, world, scored, feature_source) or EXIT_OK
    return EXIT_OK


def _write_report(
    args: argparse.Namespace,
    contents: BagContents,
    results: Mapping[str, Mapping[str, Any]],
    episodes: Mapping[str, InstructionEpisode],
    world: World,
    scored: scoring.Scored,
    feature_source: str,
) -> int | None:
    """``--report DIR`` (:mod:`selfmon_ros.report`): None when written, else the exit status."""
    from selfmon_ros import report

    try:
        traces = report.collect_traces(contents, results, episodes, scored.per_episode)
        info = report.run_info(contents, run_setup.CUSTOM_PREFIX, feature_source)
        bag = str(contents.path)
        index = report.write_report(args.report, traces, world, scored.aggregate, info, bag, progress=not args.quiet)
    except (FormatError, ValueError, OSError) as error:
        _say(f"error: the report: {error}")
        return EXIT_CONFIG_ERROR
    _say(f"wrote the report {index} ({len(traces)} episode pictures beside it, in {index.parent})")
    return None


def _files(paths: dataset.DatasetPaths) -> str:
    return ", ".join(p.name for p in paths.episodes)


# -- command line -------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Run the sim and the agent as ROS 2 nodes, record every topic to a rosbag2 "
        "bag (MCAP) and print the VLN metrics; or recompute them from a bag.",
    )
    dataset.add_dataset_arguments(parser, default_split="val_unseen")
    parser.add_argument(
        "--from-bag",
        type=Path,
        metavar="BAG",
        help="recompute the metrics from a recorded bag instead of running the nodes",
    )
    run = parser.add_argument_group("live run")
    run.add_argument("--checkpoint", default="", help="agent checkpoint (default: the shipped one)")
    run.add_argument("--mode", choices=MODES, default="progress", help="agent decoding (default: progress)")
    run.add_argument("--device", default="cpu", help="torch device of the agent (default: cpu)")
    run.add_argument(
        "--max-backtracks",
        type=int,
        default=-1,
        help="progress inference: walk-backs per episode; -1 = the checkpoint's max_steps",
    )
    run.add_argument(
        "--progress-margin",
        type=float,
        default=0.0,
        help="progress inference: walk back only when the estimate falls by more than this (default 0: any fall)",
    )
    run.add_argument(
        "--rollback-width",
        type=int,
        default=ROLLBACK_WIDTH,
        help=f"rollback: candidates weighed per viewpoint (default {ROLLBACK_WIDTH}, the released code's beam size)",
    )
    threads_help = (
        "torch threads of the agent (default 1: it shares the machine with the sim and the recorder, "
        "and torch's threads wait for each other's cores); 0 = torch's default"
    )
    run.add_argument("--agent-threads", type=int, default=1, help=threads_help)
    run.add_argument(
        "--agent-cache-mb",
        type=float,
        default=0.0,
        help="the agent's projection cache in MB; 0 (default) = as in-process inference, so the "
        "figures equal `agent eval` bit for bit",
    )
    run.add_argument(
        "--weight-precision",
        choices=("", *WEIGHT_PRECISIONS),
        default="",
        help="how the agent stores its weights: float32, or float16 / int8 (CPU; faster, rounded); "
        "default: the checkpoint's",
    )
    run.add_argument("--instr-ids", nargs="+", default=None, metavar="ID", help="episodes to run, in this order")
    run.add_argument("--max-episodes", type=int, default=0, help="run at most this many episodes; 0 = all")
    run.add_argument(
        "--max-steps", type=int, default=0, help="the sim's moves per episode; 0 = what the checkpoint and mode can use"
    )
    run.add_argument("--step-timeout", type=float, default=5.0, help="seconds the agent has per step (default 5)")
    run.add_argument(
        "--concurrent-episodes",
        type=int,
        default=DEFAULT_CONCURRENT_EPISODES,
        help=f"episodes the sim serves at once, each under its own keys (1..{messages.MAX_CONCURRENT_EPISODES}, "
        f"with --step-batches 1..{messages.MAX_BATCHED_EPISODES}; "
        f"default {DEFAULT_CONCURRENT_EPISODES}, see bench/bench_ros.py); results do not depend on it",
    )
    run.add_argument(
        "--step-batches",
        action="store_true",
        help="the sim sends the steps due at once as one batch and the agent answers them at once "
        "(msg_docs/step_batches.md): fewer messages per step, no /agent_pose, /agent_path or per-step agent "
        "topics; results do not depend on it",
    )
    run.add_argument(
        "--bag", type=Path, help=f"bag directory to create (default: {DEFAULT_BAG_DIR}/<mode>_<date>_<time>)"
    )
    run.add_argument(
        "--exclude-topics",
        nargs="+",
        default=(),
        choices=messages.UNSCORED_TOPICS,
        metavar="TOPIC",
        help="record without these topics (as ros2 bag record --exclude-topics), only viewers' and monitoring "
        f"ones: {', '.join(messages.UNSCORED_TOPICS)}; a node builds no markers or path nobody reads, so a run "
        "without them is faster; scores, --from-bag and --report are unchanged",
    )
    run.add_argument("--log-dir", type=Path, help="where the nodes' logs go (default: beside the bag)")
    run.add_argument(
        "--domain-id",
        type=int,
        metavar="N",
        help="ROS_DOMAIN_ID of the run; a domain with other nodes on it is an error "
        "(default: a free one, found by listening; an exported ROS_DOMAIN_ID is not used)",
    )
    parser.add_argument(
        "--metrics-json", type=Path, metavar="FILE", help="also write the per-episode and aggregate figures as JSON"
    )
    parser.add_argument(
        "--report",
        type=Path,
        metavar="DIR",
        help="also draw the run from its bag: one PNG per episode (map, progress, text attention) and a "
        "self-contained DIR/index.html with the metrics table (created if missing; its files are replaced)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.report is not None and args.report.exists() and not args.report.is_dir():
        _say(f"error: --report {args.report}: exists and is not a directory")
        return EXIT_CONFIG_ERROR
    return run_command(PROG, lambda: run_from_bag(args) if args.from_bag is not None else run_live(_checked(args)))


def _checked(args: argparse.Namespace) -> argparse.Namespace:
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        raise ValueError(f"--domain-id must be in 0..232, got {args.domain_id}")
    most = messages.most_concurrent_episodes(args.step_batches)
    if not 1 <= args.concurrent_episodes <= most:
        raise ValueError(
            f"--concurrent-episodes must be in 1..{most} ({messages.MAX_BATCHED_EPISODES} with --step-batches), "
            f"got {args.concurrent_episodes}"
        )
    if args.max_episodes < 0 or args.max_steps < 0 or args.step_timeout <= 0 or args.max_backtracks < -1:
        raise ValueError("--max-episodes and --max-steps must be >= 0, --step-timeout > 0, --max-backtracks >= -1")
    if args.rollback_width < 1:
        raise ValueError(f"--rollback-width must be >= 1, got {args.rollback_width}")
    return args


if __name__ == "__main__":
    sys.exit(main())
