"""rosbag2 bags without ROS: round trip, ros2-bag-record layout, and bags cut short by a kill."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from selfmon_ros import bag, messages
from selfmon_ros.bag import BagError, BagWriter, read_bag, repair_bag, storage_file, typestore

TYPES = typestore().types
EPISODES = 4
STEPS_PER_EPISODE = 3


def joint_state(key: str, count: int) -> object:
    Header, Time = TYPES["std_msgs/msg/Header"], TYPES["builtin_interfaces/msg/Time"]
    return TYPES["sensor_msgs/msg/JointState"](
        header=Header(stamp=Time(sec=7, nanosec=11), frame_id=key),
        name=["STOP", *(f"vp{i}" for i in range(1, count))],
        position=np.linspace(0.0, 1.0, count),
        velocity=np.zeros(count),
        effort=np.arange(count, dtype=np.float64),
    )


def float_array(key: str, rows: int, columns: int) -> object:
    Dim, Layout = TYPES["std_msgs/msg/MultiArrayDimension"], TYPES["std_msgs/msg/MultiArrayLayout"]
    layout = Layout(
        dim=[Dim(label=key, size=rows, stride=rows * columns), Dim(label="feature", size=columns, stride=columns)],
        data_offset=0,
    )
    return TYPES["std_msgs/msg/Float32MultiArray"](layout=layout, data=np.arange(rows * columns, dtype=np.float32) / 7)


def chosen_viewpoint(key: str, viewpoint: str) -> object:
    """An answer of the type the bag records for it (a keyed KeyValue, or a plain String in older contracts)."""
    msgtype = bag.TOPIC_TYPES[messages.TOPIC_CHOSEN_VIEWPOINT]
    if msgtype == "diagnostic_msgs/msg/KeyValue":
        return TYPES[msgtype](key=key, value=viewpoint)
    return TYPES[msgtype](data=viewpoint)


def episode_messages(episode: int) -> list[tuple[str, object]]:
    """What one episode puts on the topics, in order (every message type of the project)."""
    String = TYPES[bag.STRING]
    out: list[tuple[str, object]] = [(messages.TOPIC_INSTRUCTION, String(data=f"walk to room {episode}"))]
    for step in range(STEPS_PER_EPISODE):
        key = f"{episode}_0/{step}"
        out += [
            (messages.TOPIC_NAVIGABLE, joint_state(key, 3 + step)),
            (messages.TOPIC_OBSERVATION, float_array(key, 3 + step, 5)),
            (messages.TOPIC_CHOSEN_VIEWPOINT, chosen_viewpoint(key, "vp1")),
            (messages.TOPIC_PROGRESS, TYPES["std_msgs/msg/Float32"](data=np.float32(0.25 * step))),
            (
                messages.TOPIC_TEXT_ATTENTION,
                TYPES["std_msgs/msg/Float32MultiArray"](
                    layout=TYPES["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                    data=np.full(4, 0.25, dtype=np.float32),
                ),
            ),
        ]
    out.append((messages.TOPIC_EPISODE_RESULT, String(data=f'{{"instr_id": "{episode}_0"}}')))
    return out


def write_episodes(path: Path, close: bool = True) -> tuple[list[bag.BagMessage], list[int]]:
    """Write EPISODES episodes, flushing after each result; the messages and the file size after each flush."""
    written, flushed_sizes, clock = [], [], 1_000_000_000
    writer = BagWriter(path, custom_data={"mode": "progress"}).open()
    for episode in range(EPISODES):
        for topic, message in episode_messages(episode):
            data = bag.serialize(message, bag.TOPIC_TYPES[topic])
            clock += 1000
            writer.write(topic, clock, data)
            written.append(bag.BagMessage(topic, bag.TOPIC_TYPES[topic], clock, data))
        writer.flush()
        flushed_sizes.append((path / f"{path.name}.mcap").stat().st_size)
    if close:
        writer.close()
    else:
        writer.abort()  # what a kill leaves: no summary, no footer, the metadata.yaml of the last flush
    return written, flushed_sizes


def test_round_trip_in_the_layout_of_ros2_bag_record(tmp_path: Path) -> None:
    path = tmp_path / "run"
    written, _ = write_episodes(path)
    assert sorted(p.name for p in path.iterdir()) == ["metadata.yaml", "run_0.mcap"]

    contents = read_bag(path)
    assert contents.complete and contents.problem is None
    assert contents.messages == written
    assert contents.custom_data == {"mode": "progress"}
    navigable = contents.on(messages.TOPIC_NAVIGABLE)[1].decode()
    assert navigable.header.frame_id == "0_0/1" and list(navigable.name) == ["STOP", "vp1", "vp2", "vp3"]
    np.testing.assert_array_equal(navigable.effort, [0.0, 1.0, 2.0, 3.0])
    observation = contents.on(messages.TOPIC_OBSERVATION)[0].decode()
    assert observation.layout.dim[0].label == "0_0/0" and observation.data.dtype == np.float32

    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert list(info)[:2] == ["version", "storage_identifier"]
    assert (info["version"], info["storage_identifier"], info["ros_distro"]) == (9, "mcap", "jazzy")
    assert info["relative_file_paths"] == ["run_0.mcap"] and info["files"][0]["path"] == "run_0.mcap"
    assert info["message_count"] == len(written)
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert set(topics) == set(bag.TOPIC_TYPES)
    for name, entry in topics.items():
        metadata = entry["topic_metadata"]
        assert metadata["type"] == bag.TOPIC_TYPES[name] and metadata["serialization_format"] == "cdr"
        assert metadata["type_description_hash"].startswith("RIHS01_")
        assert entry["message_count"] == sum(m.topic == name for m in written)
        (qos,) = metadata["offered_qos_profiles"]
        spec = messages.TOPIC_QOS[name]
        assert (qos["reliability"], qos["durability"], qos["depth"]) == (spec.reliability, spec.durability, spec.depth)

    # Independent readers: rosbags' own, and the MCAP reference library with the file's summary.
    with Reader(path) as reader:
        assert reader.message_count == len(written) and reader.ros_distro == "jazzy"
    with storage_file(path).open("rb") as stream:
        mcap = make_reader(stream)
        assert mcap.get_summary().statistics.message_count == len(written)
        schemas = {channel.topic: schema.name for schema, channel, _ in mcap.iter_messages()}
        assert schemas == {m.topic: m.msgtype for m in written}


def test_cdr_is_what_rclpy_sends(tmp_path: Path) -> None:
    """The recorder stores rclpy's raw bytes; the bag reader decodes them (and the reverse)."""
    sent = JointState(name=["STOP", "a"], position=[0.0, 1.5], velocity=[0.0, 0.0], effort=[0.0, 2.25])
    sent.header.frame_id = "5_1/3"
    with BagWriter(tmp_path / "b", topics={messages.TOPIC_NAVIGABLE: bag.TOPIC_TYPES[messages.TOPIC_NAVIGABLE]}) as w:
        w.write(messages.TOPIC_NAVIGABLE, 1, serialize_message(sent))
    (message,) = read_bag(tmp_path / "b").messages
    decoded = message.decode()
    assert decoded.header.frame_id == "5_1/3" and list(decoded.name) == ["STOP", "a"]
    np.testing.assert_array_equal(decoded.effort, [0.0, 2.25])
    assert deserialize_message(bag.serialize(TYPES[bag.STRING](data="STOP"), bag.STRING), String).data == "STOP"


def test_a_killed_recording_is_read_up_to_the_last_flushed_episode(tmp_path: Path) -> None:
    path = tmp_path / "killed"
    written, sizes = write_episodes(path, close=False)
    assert (path / "metadata.yaml").exists()  # the early one (cut copies below have none: an older bag)
    per_episode = len(written) // EPISODES

    contents = read_bag(path)
    assert not contents.complete and "the writer never closed the bag" in contents.problem
    assert contents.messages == written  # every episode was flushed

    # Cut the file: the episodes whose chunk lies wholly before the cut survive. (A flush
    # writes the chunk, then its message index; a cut inside the index spares the chunk.)
    data = (path / "killed.mcap").read_bytes()
    cuts = {sizes[0] + 10: 1, sizes[1]: 2, sizes[1] + 1: 2, sizes[2] - 1: 3, sizes[3] - 10: 4}
    for cut, surviving in cuts.items():
        cut_dir = tmp_path / f"cut_{cut}"
        cut_dir.mkdir()
        (cut_dir / "killed.mcap").write_bytes(data[:cut])
        recovered = read_bag(cut_dir)
        assert recovered.messages == written[: surviving * per_episode], cut
        assert not recovered.complete and "no metadata.yaml" in recovered.problem
    assert "cut inside a record at byte" in read_bag(tmp_path / f"cut_{sizes[0] + 10}").problem

    # A recovered bag can be rewritten as a complete one.
    cut_dir = tmp_path / f"cut_{sizes[2] - 1}"
    repaired = tmp_path / "repaired"
    repair_bag(cut_dir, repaired)
    again = read_bag(repaired)
    assert again.complete and again.messages == written[: 3 * per_episode]
    with Reader(repaired) as reader:
        assert reader.message_count == 3 * per_episode


def test_a_complete_mcap_without_metadata_is_read_whole(tmp_path: Path) -> None:
    path = tmp_path / "run"
    written, _ = write_episodes(path)
    (path / "metadata.yaml").unlink()
    contents = read_bag(path)
    assert contents.messages == written and not contents.complete
    assert "MCAP file itself is complete" in contents.problem
    assert read_bag(storage_file(path)).messages == written  # a bare .mcap file works too


def test_bad_paths_and_topics_are_refused_with_the_path(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="bag not found"):
        read_bag(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="no .mcap file"):
        read_bag(tmp_path / "empty")
    (tmp_path / "fake").mkdir()
    (tmp_path / "fake" / "fake.mcap").write_bytes(b"not an mcap file")
    with pytest.raises(BagError, match="not an MCAP file"):
        read_bag(tmp_path / "fake")
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "fake").open()
    with pytest.raises(BagError, match="selfmon_ros.bag.state"):
        BagWriter(tmp_path / "own", custom_data={bag.BAG_STATE_KEY: "closed"})
    with BagWriter(tmp_path / "ok") as writer:
        with pytest.raises(BagError, match="'/elsewhere' is not one of the bag's topics"):
            writer.write("/elsewhere", 1, b"")
    shutil.rmtree(tmp_path / "ok")


def _info(path: Path) -> dict:
    return yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def _indexed_messages(mcap_file: Path) -> list[bag.BagMessage]:
    """The messages as the MCAP reference library's indexed reader (summary, chunk indexes) gives them."""
    with mcap_file.open("rb") as stream:
        reader = make_reader(stream)
        assert reader.get_summary() is not None
        return [
            bag.BagMessage(channel.topic, schema.name, message.log_time, message.data)
            for schema, channel, message in reader.iter_messages()
        ]


def _files(path: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(path.iterdir())}


def test_the_bag_holds_its_metadata_from_open_on(tmp_path: Path) -> None:
    """open() writes metadata.yaml in close()'s layout, naming the file on disk; flush() updates the counts."""
    path = tmp_path / "run"
    writer = BagWriter(path, custom_data={"mode": "progress"}).open()
    early = _info(path)
    assert (early["version"], early["storage_identifier"], early["ros_distro"]) == (9, "mcap", "jazzy")
    assert early["relative_file_paths"] == ["run.mcap"] and early["files"][0]["path"] == "run.mcap"
    assert (path / "run.mcap").is_file()  # what rosbags writes until close() renames it
    assert early["custom_data"] == {"mode": "progress", bag.BAG_STATE_KEY: "recording"}
    assert early["message_count"] == 0 and {t["message_count"] for t in early["topics_with_message_count"]} == {0}
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in early["topics_with_message_count"]}
    assert set(topics) == set(bag.TOPIC_TYPES)
    for name, metadata in topics.items():
        (qos,) = metadata["offered_qos_profiles"]
        spec = messages.TOPIC_QOS[name]
        assert (qos["reliability"], qos["durability"], qos["depth"]) == (spec.reliability, spec.durability, spec.depth)

    data = bag.serialize(TYPES[bag.STRING](data="walk"), bag.STRING)
    writer.write(messages.TOPIC_INSTRUCTION, 5_000, data)
    writer.write(messages.TOPIC_INSTRUCTION, 7_000, data)
    writer.flush()
    flushed = _info(path)
    assert flushed["message_count"] == 2 and flushed["files"][0]["message_count"] == 2
    assert flushed["starting_time"] == {"nanoseconds_since_epoch": 5_000} and flushed["duration"] == {
        "nanoseconds": 2_000
    }
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in flushed["topics_with_message_count"]}
    assert counts == {**dict.fromkeys(bag.TOPIC_TYPES, 0), messages.TOPIC_INSTRUCTION: 2}
    assert not (path / "metadata.yaml.tmp").exists()

    writer.close()
    final = _info(path)
    assert list(final) == list(early)  # the same layout, key order included
    assert [t["topic_metadata"] for t in final["topics_with_message_count"]] == list(topics.values())
    assert final["relative_file_paths"] == ["run_0.mcap"] and (path / "run_0.mcap").is_file()
    assert final["custom_data"] == {"mode": "progress", bag.BAG_STATE_KEY: "closed"}
    assert {k: final[k] for k in ("message_count", "starting_time", "duration")} == {
        k: flushed[k] for k in ("message_count", "starting_time", "duration")
    }
    contents = read_bag(path)
    assert contents.complete and contents.custom_data == {"mode": "progress"}


def test_a_killed_bag_keeps_its_metadata_and_is_repaired(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "killed"
    written, _ = write_episodes(path, close=False)
    assert sorted(p.name for p in path.iterdir()) == ["killed.mcap", "metadata.yaml"]  # abort() keeps the early one
    assert _info(path)["relative_file_paths"] == ["killed.mcap"]
    assert _info(path)["message_count"] == len(written)  # as of the last flush
    with pytest.raises(McapError), (path / "killed.mcap").open("rb") as stream:  # no summary, no footer
        list(make_reader(stream).iter_messages())

    contents = read_bag(path)
    assert not contents.complete
    assert "the writer never closed the bag" in contents.problem and "no summary or footer" in contents.problem
    assert contents.custom_data == {"mode": "progress"}
    assert contents.messages == written
    before = _files(path)

    assert bag.main(["repair", str(path)]) == 0
    out = capsys.readouterr().out
    repaired = tmp_path / "killed_repaired"
    assert f"wrote {repaired}: {len(written)} messages recovered from {path}" in out
    assert "was incomplete" in out and "no summary or footer" in out
    assert _files(path) == before  # the killed bag is left as it was
    assert sorted(p.name for p in repaired.iterdir()) == ["killed_repaired_0.mcap", "metadata.yaml"]
    with Reader(repaired) as reader:
        assert reader.message_count == len(written)
        assert [(c.topic, t, bytes(d)) for c, t, d in reader.messages()] == [
            (m.topic, m.timestamp, m.data) for m in written
        ]
    assert _info(repaired)["custom_data"] == {"mode": "progress", bag.BAG_STATE_KEY: "closed"}
    assert _indexed_messages(storage_file(repaired)) == written
    again = read_bag(repaired)
    assert again.complete and again.problem is None
    assert again.custom_data == {"mode": "progress"} and again.messages == written

    # The target exists now: a clear error naming it, and nothing is touched.
    assert bag.main(["repair", str(path)]) == 2
    error = capsys.readouterr().err
    assert error.startswith("selfmon_ros.bag: error: ") and str(repaired) in error and "exists already" in error
    assert len(error.strip().splitlines()) == 1
    assert read_bag(repaired).messages == written and _files(path) == before


@pytest.mark.parametrize(
    "cut_episodes",
    [
        (lambda sizes: sizes[3] - 5, EPISODES),  # inside the last message index
        (lambda sizes: sizes[2] + 10, EPISODES - 1),
    ],  # inside the last chunk
    ids=["few-bytes", "mid-chunk"],
)
def test_a_killed_bag_cut_inside_a_record_is_repaired(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], cut_episodes
) -> None:
    cut_at, surviving = cut_episodes
    path = tmp_path / "killed"
    written, sizes = write_episodes(path, close=False)
    mcap_file = path / "killed.mcap"
    assert mcap_file.stat().st_size == sizes[-1]
    with mcap_file.open("r+b") as stream:
        stream.truncate(cut_at(sizes))
    kept = written[: surviving * (len(written) // EPISODES)]

    contents = read_bag(path)
    assert not contents.complete and "cut inside a record at byte" in contents.problem
    assert contents.messages == kept and contents.custom_data == {"mode": "progress"}
    out_dir = tmp_path / "new"
    assert bag.main(["repair", str(path), "--out", str(out_dir)]) == 0
    out = capsys.readouterr().out
    assert f"wrote {out_dir}: {len(kept)} messages" in out and "cut inside a record" in out
    assert _indexed_messages(storage_file(out_dir)) == kept
    assert read_bag(out_dir).custom_data == {"mode": "progress"}


def test_repair_and_echo_on_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert bag.main(["repair", str(tmp_path / "nothing")]) == 2
    error = capsys.readouterr().err
    assert error == f"selfmon_ros.bag: error: bag not found: {tmp_path / 'nothing'}\n"
    (tmp_path / "fake").mkdir()
    (tmp_path / "fake" / "fake.mcap").write_bytes(b"not an mcap file")
    assert bag.main(["repair", str(tmp_path / "fake")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err and not (tmp_path / "fake_repaired").exists()

    path = tmp_path / "run"
    written, _ = write_episodes(path)  # a closed bag is copied whole
    assert bag.main(["repair", str(path)]) == 0
    assert "was complete already" in capsys.readouterr().out
    assert read_bag(tmp_path / "run_repaired").messages == written

    assert bag.repaired_path(Path(".")) == Path.cwd().with_name(Path.cwd().name + "_repaired")
    assert bag.repaired_path(tmp_path / "run" / "run_0.mcap") == tmp_path / "run" / "run_0_repaired"

    # The echo usage of scripts/demo.sh, unchanged (a killed bag is echoed too).
    killed = tmp_path / "killed"
    write_episodes(killed, close=False)
    for echoed in (path, killed):
        assert bag.main([str(echoed), "--topic", messages.TOPIC_PROGRESS, "--count", "2"]) == 0
        assert capsys.readouterr().out == "data: 0.0\n---\ndata: 0.25\n---\n"


def test_the_writer_thread_syncs_every_episode_and_rewrites_the_counts_at_most_every_interval(tmp_path: Path) -> None:
    """A sync makes an episode survive a kill at once; metadata.yaml's counts may lag by the interval."""
    from selfmon_ros.recorder import BagWriterThread

    path = tmp_path / "run"
    writer = BagWriter(path).open()
    thread = BagWriterThread(writer, metadata_every_s=3600.0)
    data = bag.serialize(TYPES[bag.STRING](data="walk"), bag.STRING)
    for episode in range(3):
        thread.put(messages.TOPIC_INSTRUCTION, 1_000 + episode, data)
        thread.put(messages.TOPIC_EPISODE_RESULT, 2_000 + episode, data, sync=True)
        deadline = time.monotonic() + 10.0
        # what a kill would leave; the first sync also rewrites the counts (after the chunk: until
        # then the file may hold no complete record at all), the others do not
        while _info(path)["message_count"] < 2 or len(read_bag(path).messages) < 2 * (episode + 1):
            assert time.monotonic() < deadline, f"episode {episode} was not synced"
            time.sleep(0.01)
        time.sleep(0.2)  # time enough for a rewrite that should not happen
        assert _info(path)["message_count"] == 2
    thread.close()
    writer.close()
    assert _info(path)["message_count"] == 6 and read_bag(path).complete
