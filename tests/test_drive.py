"""The sim's drive mode over real DDS: a simulated base closes the loop, and the walks equal jump mode's."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from nav_msgs.msg import Odometry
from std_msgs.msg import String

from agent_processes import (
    MAX_STEPS,
    START_TIMEOUT_S,
    TinyAgent,
    agent_command,
    assert_clean_exit,
    node_process,
    received,
    ros_node,
    sim_command,
    spin_until,
)
from selfmon_ros import messages
from selfmon_ros.agent.decoding import GREEDY
from selfmon_ros.agent.inference import metrics_per_episode

pytestmark = pytest.mark.ros

EPISODES = 3
LINEAR_SPEED = 10.0  # m/s: fast, so the test is short; the motion is the same at any speed
ANGULAR_SPEED = 20.0  # rad/s


def test_drive_mode_walks_the_jump_trajectories_and_publishes_odometry(tiny: TinyAgent, node_env, tmp_path: Path):
    walks = tiny.reference(GREEDY).episodes
    moving = [e for e, walk in zip(tiny.episodes, walks, strict=True) if len(walk.leaderboard) > 1]
    episodes = moving[:EPISODES]  # the untrained agent stops at once in some episodes: drive in others
    reference = tiny.reference(GREEDY, episodes)
    expected = metrics_per_episode(reference, tiny.world, episodes)["leaderboard"]
    sim = sim_command(
        tiny.root,
        *("-p", "motion:=drive", "-p", f"linear_speed:={LINEAR_SPEED}", "-p", f"angular_speed:={ANGULAR_SPEED}"),
        *("-p", f"episodes:=[{','.join(e.instr_id for e in episodes)}]", "-p", f"max_steps:={MAX_STEPS}"),
        *("-p", "step_timeout:=30.0"),
        *("-p", "exit_when_done:=true"),
    )
    with ros_node("drive_test") as (node, executor):
        results: list[dict] = received(node, String, messages.TOPIC_EPISODE_RESULT, lambda m: json.loads(m.data))
        odometry: list[Odometry] = received(node, Odometry, messages.TOPIC_ODOM)
        with (
            node_process("agent", agent_command(tiny.checkpoint, GREEDY), node_env, tmp_path) as agent,
            node_process("sim", sim, node_env, tmp_path) as sim_process,
        ):
            spin_until(executor, lambda: len(results) == len(episodes), START_TIMEOUT_S + 60.0)
            code = sim_process.process.wait(timeout=START_TIMEOUT_S)
        assert_clean_exit(sim_process, code)
        assert "Traceback" not in agent.log()

    assert [r["instr_id"] for r in results] == [e.instr_id for e in episodes]
    for result, walked in zip(results, reference.episodes, strict=True):
        assert [tuple(step) for step in result["trajectory"]] == walked.leaderboard, result["instr_id"]
        assert result["metrics"] == expected[result["instr_id"]].as_dict()
    moves = sum(len(e.leaderboard) - 1 for e in reference.episodes)
    assert moves > 0 and odometry, "no move was driven"
    assert {o.header.frame_id for o in odometry} == {"map"} and {o.child_frame_id for o in odometry} == {"base_link"}
    stops = [o for o in odometry if o.twist.twist.linear.x == 0.0 and o.twist.twist.angular.z == 0.0]
    assert len(stops) == moves  # one standstill report on each arrival
    fastest = max(abs(o.twist.twist.linear.x) for o in odometry)
    assert fastest == pytest.approx(LINEAR_SPEED) and fastest <= LINEAR_SPEED + 2e-8
    assert max(abs(o.twist.twist.angular.z) for o in odometry) <= ANGULAR_SPEED + 1e-9
    for o in odometry:
        q = o.pose.pose.orientation
        assert math.isclose(q.x, 0.0) and math.isclose(q.y, 0.0) and math.isclose(q.z**2 + q.w**2, 1.0)
