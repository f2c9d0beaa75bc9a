"""``evaluate --from-bag BAG --report DIR``: one PNG per episode and a self-contained index.html.

The ROS-free tests write a small bag with :class:`BagWriter` (rosbags' message types, no
rclpy) for episodes of a generated tiny world, as the sim and the agent would record them:
the announcement, the keyed progress and text attention of every step the decoder ran
(none right after a walk-back), and the result. The ``ros`` test reports a live run.
"""

from __future__ import annotations

import base64
import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from graph_sim import formats
from graph_sim.synthetic.generate import SyntheticConfig, generate
from graph_sim.tokens import tokenize
from graph_sim.world import World
from selfmon_ros import bag, episode_messages, evaluate, messages, report, scoring
from selfmon_ros.bag import BagWriter, read_bag

TYPES = bag.typestore().types
CONFIG = SyntheticConfig(
    scale=0.05, dim=16, train_paths_per_house=4, val_seen_paths_per_house=2, eval_paths_per_house=3
)
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
FULL_NAMES = (
    "Navigation error",
    "Success rate",
    "Oracle success rate",
    "Success weighted by (normalised inverse) path length",
    "Normalised dynamic time warping",
    "Success weighted by nDTW",
    "Coverage weighted by length score",
    "Trajectory length",
    "metres",
)


@pytest.fixture(scope="module")
def world_data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, World, list[formats.InstructionEpisode]]:
    root = tmp_path_factory.mktemp("report_world") / "dataset"
    generate(root, CONFIG, progress=False)
    episodes = formats.expand_instructions(formats.load_episodes(root / "R2R_val_unseen.json"))
    return root, World.from_connectivity_dir(root / "connectivity", cache_dir=None), episodes


def float_array(key: str, values: np.ndarray) -> object:
    Dim, Layout = TYPES["std_msgs/msg/MultiArrayDimension"], TYPES["std_msgs/msg/MultiArrayLayout"]
    data = np.asarray(values, dtype=np.float32)
    layout = Layout(dim=[Dim(label=key, size=data.size, stride=data.size)], data_offset=0)
    return TYPES[bag.FLOAT32_ARRAY](layout=layout, data=data)


class Recording:
    """A bag being written the way evaluate records a run, one message at a time."""

    def __init__(self, path: Path, root: Path) -> None:
        custom = {
            "selfmon_ros.connectivity": str(root / "connectivity"),
            "selfmon_ros.episode_files": json.dumps([str(root / "R2R_val_unseen.json")]),
            "selfmon_ros.mode": "progress",
        }
        self.writer = BagWriter(path, custom_data=custom).open()
        self.clock = 1_000_000_000

    def write(self, topic: str, message: object) -> None:
        self.clock += 1000
        self.writer.write(topic, self.clock, bag.serialize(message, bag.TOPIC_TYPES[topic]))

    def announce(self, episode: formats.InstructionEpisode) -> None:
        announcement = TYPES[bag.KEY_VALUE](key=episode.instr_id, value=episode.instruction)
        self.write(messages.TOPIC_EPISODE_INSTRUCTION, announcement)

    def step(self, instr_id: str, step: int, progress: float, attention: np.ndarray) -> None:
        key = messages.make_key(instr_id, step)
        self.write(messages.TOPIC_PROGRESS_KEYED, float_array(key, np.array([progress])))
        self.write(messages.TOPIC_TEXT_ATTENTION, float_array(key, attention))

    def result(self, episode: formats.InstructionEpisode, walk: list[str], world: World, status: str) -> None:
        scores = episode_messages.score_episode(walk, episode.path, world.distance_fn(episode.scan), status)
        trajectory = [(vp, 0.0, 0.0) for vp in walk]
        text = episode_messages.episode_result_json(
            episode.instr_id, episode.scan, trajectory, status, scores.as_dict()
        )
        self.write(messages.TOPIC_EPISODE_RESULT, TYPES[bag.STRING](data=text))

    def close(self) -> None:
        self.writer.close()


def attention_of(length: int, peak: int) -> np.ndarray:
    weights = np.full(length, 0.1 / max(length - 1, 1))
    weights[peak % length] = 0.0
    weights[peak % length] = 1.0 - weights.sum()
    return weights


def walk_with_a_walk_back(path: tuple[str, ...]) -> list[str]:
    """The reference path with a walk back from its third viewpoint to its second, and on again."""
    return [path[0], path[1], path[2], path[1], *path[2:]]


def record_episode(
    recording: Recording, episode: formats.InstructionEpisode, walk: list[str], world: World, length: int
) -> None:
    """Announcement, the decoder's streams (not at the step right after a walk-back), result."""
    recording.announce(episode)
    backs = set(report.backtrack_moves(walk))
    for step in range(len(walk)):  # the last step is the STOP
        if step not in backs:  # arriving from a walk back, the agent resumes without decoding
            recording.step(episode.instr_id, step, min(1.0, 0.2 + 0.15 * step), attention_of(length, step))
    recording.result(episode, walk, world, episode_messages.STATUS_STOPPED)


def png_size(path_or_bytes: Path | bytes) -> tuple[int, int]:
    data = path_or_bytes.read_bytes() if isinstance(path_or_bytes, Path) else path_or_bytes
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR", "not a PNG"
    return struct.unpack(">II", data[16:24])


def test_a_report_from_a_bag_draws_every_episode_and_writes_a_self_contained_sortable_page(
    world_data, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, world, episodes = world_data
    walked, stopped, cut = episodes[0], episodes[3], episodes[4]
    recording = Recording(tmp_path / "bag", root)
    tokens = len(tokenize(walked.instruction))
    record_episode(recording, walked, walk_with_a_walk_back(walked.path), world, tokens + 1)
    record_episode(recording, stopped, [stopped.path[0]], world, len(tokenize(stopped.instruction)) + 1)
    record_episode(recording, cut, list(cut.path), world, 6)  # max_words 6: five tokens kept, then <eos>
    recording.close()

    out = tmp_path / "report"
    assert evaluate.main(["--from-bag", str(tmp_path / "bag"), "--report", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert f"wrote the report {out / 'index.html'}" in err

    ids = [walked.instr_id, stopped.instr_id, cut.instr_id]
    assert sorted(p.name for p in out.iterdir()) == sorted([f"{i}.png" for i in ids] + ["index.html"])
    for instr_id in ids:
        assert png_size(out / f"{instr_id}.png") == report.PNG_SIZE

    page = (out / "index.html").read_text(encoding="utf-8")
    for name in FULL_NAMES:
        assert name in page, name
    for abbreviation in ("NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "CLS", "TL", "Steps"):
        assert f"<td><b>{abbreviation}</b></td>" in page
    episode_rows = re.findall(r'<tr class="(?:ok|fail)">(.*?)</tr>', page, flags=re.S)
    assert len(episode_rows) == 3
    assert [re.search(r"<td>(.*?)</td>", row).group(1) for row in episode_rows] == ids
    assert 'data-value="1.0">yes</td>' in episode_rows[0] and 'data-value="0.0">no</td>' in episode_rows[1]
    # Thumbnails are data URIs (valid PNGs) linking to the full picture beside the page.
    uris = re.findall(r'<img src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(uris) == 3
    assert png_size(base64.b64decode(uris[0]))[0] == report.THUMBNAIL_WIDTH
    assert re.findall(r'<a href="([^"]+\.png)"', page) == [f"{i}.png" for i in ids]
    # Self-contained: inline CSS and JS, nothing fetched; a click on a header sorts the rows.
    assert "<style>" in page and "<script>" in page and 'class="sortable episodes"' in page
    assert 'addEventListener("click"' in page and "rows.sort(" in page
    assert not re.search(r"(src|href)=\"(https?:)?//", page) and "<link" not in page and "@import" not in page


def test_the_trace_of_an_episode_is_its_last_attempt_with_a_result(world_data, tmp_path: Path) -> None:
    root, world, episodes = world_data
    episode = episodes[1]
    recording = Recording(tmp_path / "bag", root)
    length = len(tokenize(episode.instruction)) + 1
    recording.announce(episode)  # an attempt interrupted by a human: no result
    recording.step(episode.instr_id, 0, 0.9, attention_of(length, 3))
    walk = walk_with_a_walk_back(episode.path)
    record_episode(recording, episode, walk, world, length)
    recording.close()

    contents = read_bag(tmp_path / "bag")
    results = scoring.dataset_results(scoring.results_in_bag(contents), [episode.instr_id])
    (trace,) = report.collect_traces(contents, results, {episode.instr_id: episode}, {})
    assert trace.viewpoints == walk and trace.reference == episode.path and trace.instruction_recorded
    assert trace.backtracks == [3]  # entry 3 walks back to entry 1 (the move of step 2)
    assert sorted(trace.progress) == [0, 1, 2, 4, 5, 6, 7] == sorted(trace.attention)
    assert trace.progress[0] == pytest.approx(0.2)  # the second attempt's, not the interrupted one's 0.9
    assert trace.step_count == len(walk)


def test_token_labels_end_with_eos_and_label_what_a_truncated_attention_holds() -> None:
    text = "Walk past the sofa, then stop."
    assert report.token_labels(text, 9) == ["walk", "past", "the", "sofa", ",", "then", "stop", ".", "<eos>"]
    assert report.token_labels(text, 4) == ["walk", "past", "the", "<eos>"]
    assert report.token_labels(text, 11) == [*tokenize(text), "?", "?", "<eos>"]
    assert report.backtrack_moves(["a", "b", "a", "c", "a", "c", "c"]) == [2, 4]
    assert report.backtrack_moves(["a", "b", "a", "b", "c", "b"]) == [2, 5]  # entry 3 is the choice after a walk-back


def test_bad_input_is_refused_naming_the_file_and_field(
    world_data, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, world, episodes = world_data
    episode = episodes[0]
    recording = Recording(tmp_path / "bag", root)
    recording.announce(episode)
    recording.step(episode.instr_id, 0, 0.5, np.full(4, 0.1))  # sums to 0.4
    recording.result(episode, [episode.path[0]], world, episode_messages.STATUS_STOPPED)
    recording.close()

    assert evaluate.main(["--from-bag", str(tmp_path / "bag"), "--report", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'bag'}, record 0, field '/text_attention'" in err and "sum to 0.4" in err
    assert not (tmp_path / "out" / "index.html").exists()

    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert evaluate.main(["--from-bag", str(tmp_path / "bag"), "--report", str(a_file)]) == 2
    assert f"--report {a_file}: exists and is not a directory" in capsys.readouterr().err


@pytest.mark.ros
def test_a_live_run_with_a_report_draws_its_episodes(tiny, node_env, tmp_path: Path) -> None:
    import subprocess

    from agent_processes import evaluate_command

    out = tmp_path / "report"
    ids = [e.instr_id for e in tiny.episodes[:2]]
    command = evaluate_command(
        tiny.root, tiny.checkpoint, tmp_path / "bag", "--agent-threads", "1", "--instr-ids", *ids, "--report", str(out)
    )
    run = subprocess.run(command, env=node_env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert f"wrote the report {out / 'index.html'}" in run.stderr
    for instr_id in ids:
        assert png_size(out / f"{instr_id}.png") == report.PNG_SIZE
    page = (out / "index.html").read_text(encoding="utf-8")
    assert len(re.findall(r'<tr class="(?:ok|fail)">', page)) == len(ids)

    # The same report again from the bag alone.
    again = tmp_path / "again"
    assert evaluate.main(["--from-bag", str(tmp_path / "bag"), "--report", str(again), "--quiet"]) == 0
    assert sorted(p.name for p in again.iterdir()) == sorted(p.name for p in out.iterdir())
