"""``evaluate`` end to end: sim + agent processes over real DDS, recorded to a bag, scored.

Each live run is the evaluator as a child process (which starts the sim and the agent as
its own children) on a tiny generated dataset with a tiny untrained checkpoint. What the
sim reports over ROS must be exactly what ``run_inference`` computes in-process on the
same episodes (trajectories and every metric, greedy and both kinds of progress inference), and
``evaluate --from-bag`` must recompute the same figures from the bag alone. A run killed
with SIGKILL leaves a bag readable up to its last finished episode; one stopped with
Ctrl-C closes its bag and its children cleanly. A checkpoint trained on geometry features
is evaluated on them by default: the source reaches the sim and the bag's metadata, and
recomputing the figures from a bag never reads features.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
import torch

from agent_processes import EXIT_TIMEOUT_S, SEED, TinyAgent, node_process
from agent_processes import evaluate_command as run_evaluate
from graph_sim import dataset
from graph_sim.features import GEOMETRY_DIM
from graph_sim.metrics import aggregate, episode_metrics
from graph_sim.panorama import ORIENTATION_DIM
from selfmon_ros import episode_messages, evaluate, messages, run_setup
from selfmon_ros.agent.checkpoint import save_checkpoint
from selfmon_ros.agent.decoding import EVENT_BACKTRACK, GREEDY, PROGRESS, ROLLBACK
from selfmon_ros.agent.inference import InferenceResult, metrics_per_episode, run_inference
from selfmon_ros.agent.model import SelfMonitoringAgent
from selfmon_ros.bag import TOPIC_TYPES, BagContents, BagWriter, read_bag
from selfmon_ros.bag import main as bag_main
from selfmon_ros.ros_messages import text_attention_from_msg

RUN_TIMEOUT_S = 80.0
CHILD_EXIT_S = 15.0  # the nodes follow a killed evaluator (SIGTERM, a clean shutdown: slow on a loaded machine)
POLL_PERIOD_S = 0.01


def evaluate_command(tiny: TinyAgent, mode: str, bag: Path, *extra: str) -> list[str]:
    return run_evaluate(
        tiny.root,
        tiny.checkpoint,
        bag,
        "--mode",
        mode,
        "--agent-threads",
        "1",
        "--instr-ids",
        *(e.instr_id for e in tiny.episodes),
        *extra,
    )


def reference_figures(tiny: TinyAgent, result: InferenceResult) -> tuple[dict, dict]:
    """Per-episode metrics of what the agent walked (its leaderboard trajectories), and their means."""
    per_episode = metrics_per_episode(result, tiny.world, tiny.episodes)["leaderboard"]
    ordered = [per_episode[e.instr_id] for e in tiny.episodes]
    return {e.instr_id: m.as_dict() for e, m in zip(tiny.episodes, ordered, strict=False)}, aggregate(ordered)


def run_to_end(command: list[str], node_env: dict[str, str], tmp_path: Path) -> tuple[int, str]:
    """The evaluator run to its end: its exit code and its log."""
    with node_process("evaluate", command, node_env, tmp_path) as run:
        code = run.process.wait(timeout=RUN_TIMEOUT_S)
    return code, run.log()


def live_run(
    tiny: TinyAgent, node_env: dict[str, str], tmp_path: Path, mode: str, *extra: str
) -> tuple[str, dict, InferenceResult]:
    """A live run into ``tmp_path / "bag"``, checked to end cleanly with ``run_inference``'s figures.

    Returns its log, its ``--metrics-json`` figures and the in-process reference.
    """
    live_json = tmp_path / "live.json"
    code, log = run_to_end(
        evaluate_command(tiny, mode, tmp_path / "bag", "--metrics-json", str(live_json), *extra), node_env, tmp_path
    )
    assert code == 0, log
    assert "Traceback" not in log and "warning" not in log, log
    reference = tiny.reference(mode)
    expected_episodes, expected_aggregate = reference_figures(tiny, reference)
    live = json.loads(live_json.read_text())
    assert live["episodes"] == expected_episodes
    assert live["aggregate"] == expected_aggregate
    return log, live, reference


def bag_results(contents: BagContents) -> list[dict]:
    """The bag's ``/episode_result`` messages, parsed, in the order recorded."""
    return [episode_messages.parse_episode_result(m.decode().data) for m in contents.on(messages.TOPIC_EPISODE_RESULT)]


def evaluations(result: InferenceResult) -> int:
    """Decoder steps of a run: every record but the decision right after a walk back."""
    return sum(
        sum(1 for k, r in enumerate(e.records) if k == 0 or e.records[k - 1]["event"] != EVENT_BACKTRACK)
        for e in result.episodes
    )


@pytest.mark.ros
@pytest.mark.parametrize("mode", [GREEDY, PROGRESS, ROLLBACK])
def test_live_run_equals_run_inference_and_the_bag_gives_the_same_figures(
    tiny: TinyAgent, node_env, tmp_path: Path, mode: str, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "bag"
    log, live, reference = live_run(tiny, node_env, tmp_path, mode)
    assert f"| {mode} over ROS |" in log

    contents = read_bag(bag)
    assert contents.complete and contents.custom_data["selfmon_ros.mode"] == mode
    results = bag_results(contents)
    assert [r["instr_id"] for r in results] == [e.instr_id for e in tiny.episodes]
    for result, episode in zip(results, reference.episodes, strict=False):
        assert [tuple(step) for step in result["trajectory"]] == episode.leaderboard, result["instr_id"]
    if mode != GREEDY:
        assert sum(e.backtracks for e in reference.episodes) > 0
    # Every topic was recorded: one choice per decision record (a walk back and a STOP at the
    # step limit included), one estimate and one attention vector per decoder step.
    # (/instruction is a person's input: nobody typed one; /odom is the drive mode's.)
    unpublished = {messages.TOPIC_INSTRUCTION, messages.TOPIC_ODOM, *messages.BATCH_TOPICS}
    assert {m.topic for m in contents.messages} == set(TOPIC_TYPES) - unpublished
    decisions = sum(len(e.records) for e in reference.episodes)
    assert len(contents.on(messages.TOPIC_CHOSEN_VIEWPOINT)) == decisions
    progress = [m.decode().data for m in contents.on(messages.TOPIC_PROGRESS)]
    assert len(progress) == evaluations(reference) and all(0.0 <= p <= 1.0 for p in progress)
    attention = contents.on(messages.TOPIC_TEXT_ATTENTION)
    assert len(attention) == len(progress)
    assert text_attention_from_msg(attention[0].decode())[0] == f"{tiny.episodes[0].instr_id}/0"

    # Drawing: every move's /goal_pose, placed by the agent from /agent_pose and /navigable
    # alone, is the position of the viewpoint it chose; the house is drawn once per scan.
    # Every step has its pose, stamped like its /navigable (a transient-local pose may come twice).
    def stamps(topic: str) -> set[tuple[int, int]]:
        return {(m.decode().header.stamp.sec, m.decode().header.stamp.nanosec) for m in contents.on(topic)}

    assert stamps(messages.TOPIC_NAVIGABLE) <= stamps(messages.TOPIC_AGENT_POSE)
    choices = [m.decode() for m in contents.on(messages.TOPIC_CHOSEN_VIEWPOINT)]
    moves = [(c.key.rsplit("/", 1)[0], c.value) for c in choices if c.value != messages.STOP_NAME]
    goals = [m.decode().pose.position for m in contents.on(messages.TOPIC_GOAL_POSE)]
    assert len(goals) == len(moves) > 0
    for goal, (instr_id, viewpoint) in zip(goals, moves, strict=True):
        expected = tiny.world[tiny.by_id[instr_id].scan].position(viewpoint)
        assert [goal.x, goal.y, goal.z] == pytest.approx(expected.tolist(), abs=1e-9)
    houses = contents.on(messages.TOPIC_HOUSE_MARKERS)
    scan_changes = 1 + sum(a.scan != b.scan for a, b in zip(tiny.episodes, tiny.episodes[1:], strict=False))
    assert len(houses) == scan_changes and {m.decode().markers[1].header.frame_id for m in houses} == {"map"}
    assert "Traceback" not in (tmp_path / "bag_logs" / "agent.log").read_text()

    # The bag alone gives the same figures (the dataset is the one its metadata names).
    capsys.readouterr()
    bag_json = tmp_path / "bag.json"
    assert evaluate.main(["--from-bag", str(bag), "--metrics-json", str(bag_json)]) == 0
    table = capsys.readouterr().out
    from_bag = json.loads(bag_json.read_text())
    assert from_bag["episodes"] == live["episodes"] and from_bag["aggregate"] == live["aggregate"]
    assert from_bag["statuses"] == live["statuses"]
    live_table = log[log.index(f"| {mode} over ROS |") :].splitlines()[0]
    assert table.splitlines()[2].replace("from bag bag", f"{mode} over ROS") == live_table


@pytest.mark.ros
def test_concurrent_episodes_walk_and_score_bit_for_bit_as_one_at_a_time(
    tiny: TinyAgent, node_env, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The sim serving 4 episodes at once: the same trajectories and figures as run_inference.

    Episodes finish in another order than they started; the means are still summed in the
    dataset's order, live and from the bag, so they are equal to the last bit.
    """
    bag = tmp_path / "bag"
    _, _, reference = live_run(tiny, node_env, tmp_path, PROGRESS, "--concurrent-episodes", "4")
    _, expected_aggregate = reference_figures(tiny, reference)

    contents = read_bag(bag)
    results = {r["instr_id"]: r for r in bag_results(contents)}
    assert sorted(results) == sorted(e.instr_id for e in tiny.episodes)
    for episode in reference.episodes:
        assert [tuple(step) for step in results[episode.instr_id]["trajectory"]] == episode.leaderboard
    # The episodes really overlapped, never more than 4. Counted from the sim's own /sim_status
    # lines: one topic from one writer keeps the sim's order, whereas a bag interleaves topics in
    # the order they reached the recorder (a result may land after the next episode's first step).
    running, most, started = set(), 0, 0
    for message in contents.messages:
        if message.topic == messages.TOPIC_SIM_STATUS:
            event, subject = message.decode().data.split(":", 1)[0].split(" ", 1)
            if event == episode_messages.EVENT_STARTED:
                running.add(subject)
                started += 1
            elif event == episode_messages.EVENT_FINISHED:
                running.discard(subject)
            most = max(most, len(running))
    assert started == len(tiny.episodes) and most == 4

    capsys.readouterr()
    bag_json = tmp_path / "bag.json"
    assert evaluate.main(["--from-bag", str(bag), "--metrics-json", str(bag_json)]) == 0
    assert json.loads(bag_json.read_text())["aggregate"] == expected_aggregate


def assert_the_bag_scores_and_reports(
    tiny: TinyAgent, tmp_path: Path, live: dict, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--from-bag`` on ``tmp_path / "bag"`` gives the live figures and draws every episode."""
    capsys.readouterr()
    bag, bag_json, report = tmp_path / "bag", tmp_path / "bag.json", tmp_path / "report"
    assert evaluate.main(["--from-bag", str(bag), "--metrics-json", str(bag_json), "--report", str(report)]) == 0
    assert json.loads(bag_json.read_text())["aggregate"] == live["aggregate"]
    assert sorted(p.stem for p in report.glob("*.png")) == sorted(e.instr_id for e in tiny.episodes)


@pytest.mark.ros
def test_step_batches_walk_and_score_bit_for_bit_as_one_at_a_time(
    tiny: TinyAgent, node_env, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """4 episodes at once in step batches: run_inference's trajectories, figures and estimates.

    The per-step topics stay silent; every batch is answered whole, under its key; the bag alone
    scores the same and its report draws every episode's progress from /progress_batch.
    """
    bag = tmp_path / "bag"
    _, live, reference = live_run(tiny, node_env, tmp_path, PROGRESS, "--concurrent-episodes", "4", "--step-batches")
    contents = read_bag(bag)
    results = {r["instr_id"]: r for r in bag_results(contents)}
    for episode in reference.episodes:
        assert [tuple(step) for step in results[episode.instr_id]["trajectory"]] == episode.leaderboard
    recorded = {m.topic for m in contents.messages}
    assert set(messages.BATCH_TOPICS) <= recorded
    per_step = (messages.TOPIC_NAVIGABLE, messages.TOPIC_CHOSEN_VIEWPOINT, messages.TOPIC_AGENT_POSE)
    assert recorded.isdisjoint(per_step)
    sent = {m.decode().name: m.decode() for m in contents.on(messages.TOPIC_NAVIGABLE_BATCH)}
    answers = [m.decode() for m in contents.on(messages.TOPIC_CHOSEN_BATCH)]
    assert len(answers) == len(sent) and max(len(a.values) for a in answers) > 1  # steps of several episodes
    for answer in answers:  # each answer names its batch and answers exactly the steps it carried
        assert [v.key for v in answer.values] == list(dict.fromkeys(v.key for v in sent[answer.name].values))
    decisions = sum(len(e.records) for e in reference.episodes)
    assert sum(len(a.values) for a in answers) == decisions
    progress = [p for m in contents.on(messages.TOPIC_PROGRESS_BATCH) for p in m.decode().position]
    assert len(progress) == evaluations(reference) and all(0.0 <= p <= 1.0 for p in progress)

    assert_the_bag_scores_and_reports(tiny, tmp_path, live, capsys)


@pytest.mark.ros
def test_a_run_without_the_viewer_topics_walks_and_scores_the_same_and_its_bag_still_reports(
    tiny: TinyAgent, node_env, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "bag"
    _, live, reference = live_run(tiny, node_env, tmp_path, GREEDY, "--exclude-topics", *messages.UNSCORED_TOPICS)
    contents = read_bag(bag)
    recorded = {m.topic for m in contents.messages}
    unpublished = {*messages.UNSCORED_TOPICS, messages.TOPIC_INSTRUCTION, *messages.BATCH_TOPICS}
    assert recorded == set(TOPIC_TYPES) - unpublished
    decisions = sum(len(e.records) for e in reference.episodes)
    assert len(contents.on(messages.TOPIC_CHOSEN_VIEWPOINT)) == decisions  # nothing of the first episodes missed

    assert_the_bag_scores_and_reports(tiny, tmp_path, live, capsys)


@pytest.mark.ros
def test_kill_9_of_the_evaluator_takes_its_nodes_down_and_leaves_a_bag_that_scores_and_repairs(
    tiny: TinyAgent, node_env, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "bag"
    with node_process("evaluate", evaluate_command(tiny, PROGRESS, bag), node_env, tmp_path, new_session=True) as run:
        first_size = _wait_for_first_flush(bag, run.process)
        children = [
            _child_running(run.process.pid, module) for module in ("selfmon_ros.agent_node", "selfmon_ros.sim_node")
        ]
        run.process.send_signal(signal.SIGKILL)  # the evaluator alone, mid-run
        run.process.wait(timeout=EXIT_TIMEOUT_S)
        killed_at = time.monotonic()
        while any(_alive(pid) for pid in children) and time.monotonic() < killed_at + CHILD_EXIT_S:
            time.sleep(POLL_PERIOD_S)
        orphans = [pid for pid in children if _alive(pid)]
        for pid in orphans:
            os.kill(pid, signal.SIGKILL)
    assert not orphans, f"children still running {CHILD_EXIT_S} s after the evaluator was killed: {orphans}"
    assert first_size > 0
    assert (bag / "metadata.yaml").exists()  # written at the start: the run's dataset survives the kill
    contents = read_bag(bag)
    assert not contents.complete and "the writer never closed the bag" in contents.problem
    assert contents.custom_data["selfmon_ros.mode"] == PROGRESS
    results = bag_results(contents)
    reference = tiny.reference(PROGRESS)
    assert 1 <= len(results) < len(tiny.episodes)
    for result, episode in zip(results, reference.episodes, strict=False):  # a prefix of the run, each episode whole
        assert result["instr_id"] == episode.instr_id
        assert [tuple(step) for step in result["trajectory"]] == episode.leaderboard

    # Scored against the dataset its metadata names: no dataset options.
    capsys.readouterr()
    figures = tmp_path / "figures.json"
    code = evaluate.main(["--from-bag", str(bag), "--metrics-json", str(figures)])
    assert code == 0
    expected_episodes, _ = reference_figures(tiny, reference)
    recovered = json.loads(figures.read_text())
    assert recovered["episodes"] == {r["instr_id"]: expected_episodes[r["instr_id"]] for r in results}
    assert recovered["complete"] is False
    assert f"{len(results)} episode results" in capsys.readouterr().err

    # repair: a complete, indexed bag the mcap library's indexed reader and rosbags both open.
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    assert bag_main(["repair", str(bag), "--out", str(tmp_path / "repaired")]) == 0
    (mcap_file,) = (tmp_path / "repaired").glob("*.mcap")
    with mcap_file.open("rb") as stream:
        indexed = list(make_reader(stream).iter_messages())
    assert len(indexed) == len(contents.messages)
    with Reader(tmp_path / "repaired") as reader:
        assert sum(1 for _ in reader.messages()) == len(contents.messages)
    assert read_bag(tmp_path / "repaired").custom_data == contents.custom_data


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped by init, counts as gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def _wait_for_first_flush(bag: Path, process) -> int:
    """The size of the bag's MCAP file once something was flushed into it (the first episode result)."""
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while time.monotonic() < deadline:
        files = list(bag.glob("*.mcap")) if bag.is_dir() else []
        if files and files[0].stat().st_size > 0:
            return files[0].stat().st_size
        assert process.poll() is None, "the evaluator exited before recording an episode"
        time.sleep(POLL_PERIOD_S)
    raise AssertionError(f"nothing flushed into {bag} within {RUN_TIMEOUT_S} s")


@pytest.mark.ros
def test_ctrl_c_mid_run_stops_the_nodes_and_closes_the_bag(tiny: TinyAgent, node_env, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    with node_process(
        "evaluate", evaluate_command(tiny, PROGRESS, bag, "--step-timeout", "60"), node_env, tmp_path
    ) as run:
        _wait_for_first_flush(bag, run.process)
        agent = _child_running(run.process.pid, "selfmon_ros.agent_node")
        os.kill(agent, signal.SIGSTOP)  # hold the run mid-episode, so Ctrl-C surely comes before its end
        try:
            run.process.send_signal(signal.SIGINT)
        finally:
            os.kill(agent, signal.SIGCONT)  # it then gets the evaluator's SIGINT
        code = run.process.wait(timeout=RUN_TIMEOUT_S)
    log = run.log()
    logs = tmp_path / "bag_logs"
    assert code == evaluate.EXIT_INTERRUPTED, log
    assert "Traceback" not in log + _read(logs / "agent.log") + _read(logs / "sim.log"), log
    assert "warning" not in log
    contents = read_bag(bag)
    assert contents.complete  # closed: summary, footer and metadata.yaml written
    finished = len(contents.on(messages.TOPIC_EPISODE_RESULT))
    assert 1 <= finished < len(tiny.episodes)
    assert f"{finished} of {len(tiny.episodes)} episodes (interrupted)" in log
    assert f"| {PROGRESS} over ROS |" in log  # the table of the finished episodes


def _child_running(parent: int, module: str) -> int:
    """The pid of ``parent``'s child process whose command line names ``module`` (Linux /proc)."""
    children = Path(f"/proc/{parent}/task/{parent}/children").read_text().split()
    for child in children:
        if module in Path(f"/proc/{child}/cmdline").read_bytes().decode(errors="replace"):
            return int(child)
    raise AssertionError(f"no child of {parent} runs {module}")


def test_bad_options_and_bags_are_refused_with_a_reason(
    tiny: TinyAgent, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert evaluate.main(["--from-bag", str(tmp_path / "none")]) == evaluate.EXIT_CONFIG_ERROR
    assert f"bag not found: {tmp_path / 'none'}" in capsys.readouterr().err
    assert (
        evaluate.main(["--dataset", str(tiny.root), "--checkpoint", str(tmp_path / "x.pt")])
        == evaluate.EXIT_CONFIG_ERROR
    )
    assert f"--checkpoint: no such file: {tmp_path / 'x.pt'}" in capsys.readouterr().err
    assert (
        evaluate.main(["--dataset", str(tiny.root), "--checkpoint", str(tiny.checkpoint), "--instr-ids", "no_such_id"])
        == evaluate.EXIT_CONFIG_ERROR
    )
    assert "--instr-ids: not in" in capsys.readouterr().err
    assert evaluate.main(["--max-episodes", "-1"]) == evaluate.EXIT_CONFIG_ERROR
    assert "--max-episodes and --max-steps must be >= 0" in capsys.readouterr().err


def _read(path: Path) -> str:
    return path.read_text(errors="replace") if path.is_file() else ""


# -------------------------------------------------------------------------- feature sources


@pytest.mark.ros
def test_a_geometry_checkpoint_is_evaluated_on_geometry_features_by_default(
    tiny: TinyAgent, node_env, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tiny.cfg.replace(feature_dim=GEOMETRY_DIM + ORIENTATION_DIM, view_features="geometry")
    torch.manual_seed(SEED)
    model = SelfMonitoringAgent(cfg, len(tiny.vocab)).eval()
    checkpoint = save_checkpoint(tmp_path / "geometry.pt", cfg, tiny.vocab, model, iteration=0)
    episodes = tiny.episodes[:3]
    command = evaluate_command(tiny, GREEDY, tmp_path / "bag", "--max-episodes", str(len(episodes)))
    command[command.index("--checkpoint") + 1] = str(checkpoint)
    code, log = run_to_end(command, node_env, tmp_path)
    assert code == 0, log
    assert "geometry features D = 18 computed from the graphs" in (tmp_path / "bag_logs" / "sim.log").read_text()

    contents = read_bag(tmp_path / "bag")
    assert contents.custom_data["selfmon_ros.feature_source"] == "geometry"
    assert contents.custom_data["selfmon_ros.features"] == ""  # the dataset's features.tsv is not read
    widths = {m.decode().layout.dim[1].size for m in contents.on(messages.TOPIC_OBSERVATION)}
    assert widths == {GEOMETRY_DIM + ORIENTATION_DIM}
    store = dataset.DatasetPaths(tiny.root / "connectivity", (), None, "geometry").open_features(episodes)
    reference = run_inference(model, tiny.vocab, tiny.world, store.get, episodes, GREEDY, cfg, batch_size=1)
    results = bag_results(contents)
    assert [r["instr_id"] for r in results] == [e.instr_id for e in episodes]
    for result, episode in zip(results, reference.episodes, strict=False):
        assert [tuple(step) for step in result["trajectory"]] == episode.leaderboard, result["instr_id"]

    capsys.readouterr()
    figures = tmp_path / "bag.json"
    assert evaluate.main(["--from-bag", str(tmp_path / "bag"), "--metrics-json", str(figures)]) == 0
    assert "(geometry features)" in capsys.readouterr().err
    assert json.loads(figures.read_text())["feature_source"] == "geometry"


def test_the_feature_source_option_overrides_the_checkpoint_and_reaches_the_sim(tiny: TinyAgent) -> None:
    parser = evaluate.build_parser()

    def sim_parameters(*argv: str, view_features: str = "synthetic") -> dict[str, object]:
        args = parser.parse_args(["--dataset", str(tiny.root), *argv])
        paths = run_setup.resolve_features(dataset.dataset_from_args(args), view_features, args.features)
        selection = run_setup.select_episodes(paths, None, 1)
        return run_setup.sim_parameters(selection, args, max_steps=5, view_dim=16)

    default = sim_parameters()
    assert default["feature_source"] == "synthetic" and default["feature_dim"] == 16
    assert default["features_file"] == str(tiny.root / "features.tsv")
    by_checkpoint = sim_parameters(view_features="geometry")
    assert by_checkpoint["feature_source"] == "geometry" and "features_file" not in by_checkpoint
    by_option = sim_parameters("--feature-source", "orientation", view_features="tsv")
    assert by_option["feature_source"] == "orientation" and "features_file" not in by_option
    explicit_file = sim_parameters(
        "--feature-source", "tsv", "--features", str(tiny.root / "features.tsv"), view_features="geometry"
    )
    assert explicit_file["feature_source"] == "tsv"
    with pytest.raises(ValueError, match="--features .* is not read: the checkpoint's view_features is 'geometry'"):
        sim_parameters("--features", str(tiny.root / "features.tsv"), view_features="geometry")


def test_a_computed_source_of_another_width_than_the_checkpoint_is_refused_before_any_process(
    tiny: TinyAgent, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "bag"
    assert (
        evaluate.main(
            [
                "--dataset",
                str(tiny.root),
                "--checkpoint",
                str(tiny.checkpoint),
                "--feature-source",
                "geometry",
                "--bag",
                str(bag),
            ]
        )
        == evaluate.EXIT_CONFIG_ERROR
    )
    assert (
        "--feature-source geometry gives D = 18 values per view, but the checkpoint expects D = 16"
        in capsys.readouterr().err
    )
    assert not bag.exists()


def test_from_bag_reads_no_features(tiny: TinyAgent, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    episode = tiny.episodes[0]
    trajectory = [(episode.path[0], episode.heading, 0.0)]
    custom = {
        "selfmon_ros.connectivity": str(tiny.root / "connectivity"),
        "selfmon_ros.episode_files": json.dumps([str(tiny.root / "R2R_val_unseen.json")]),
        "selfmon_ros.features": str(tmp_path / "gone" / "features.tsv"),  # moved away since the run
        "selfmon_ros.feature_source": "tsv",
    }
    with BagWriter(tmp_path / "bag", custom_data=custom) as writer:
        text = episode_messages.episode_result_json(
            episode.instr_id, episode.scan, trajectory, episode_messages.STATUS_STOPPED
        )
        writer.write(messages.TOPIC_EPISODE_RESULT, 1, serialize_message(String(data=text)))
    figures = tmp_path / "figures.json"
    assert evaluate.main(["--from-bag", str(tmp_path / "bag"), "--metrics-json", str(figures)]) == 0, (
        capsys.readouterr().err
    )
    recovered = json.loads(figures.read_text())
    assert list(recovered["episodes"]) == [episode.instr_id] and recovered["feature_source"] == "tsv"
    expected = episode_metrics([episode.path[0]], episode.path, tiny.world.distance_fn(episode.scan))
    assert recovered["episodes"][episode.instr_id] == expected.as_dict()
