#!/usr/bin/env python3
"""Soak the ROS loop: the sim and the agent over loopback DDS for many episodes, RSS of both.

Starts the ``sim`` (``exit_when_done``) and the ``agent`` as child processes with the
shipped checkpoint (or ``--checkpoint``) on ``--episodes`` episodes of a split (default:
the synthetic benchmark's ``train``, 6,480 instructions), counts ``/episode_result`` in
this process, and reads each child's resident memory (``VmRSS`` in ``/proc``) every
``--every`` episodes. Prints the table and the growth after warm-up: RSS at the last
reading minus RSS at ``--warmup`` episodes. Target: at most 5 MB for each node.

    .venv/bin/python bench/soak_ros.py [--episodes 1000] [--every 100] [--warmup 100]
        [--split train] [--mode progress] [--threads 1] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from selfmon_ros import episode_messages, messages  # noqa: E402
from selfmon_ros.agent.modes import WALK_MODES, max_moves  # noqa: E402
from selfmon_ros.ros_env import apply_loopback_env, loopback_env  # noqa: E402

MB = 1024.0
START_TIMEOUT_S = 60.0
STALL_TIMEOUT_S = 60.0  # no result for this long: the soak failed


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for pid {pid}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--every", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=100)
    parser.add_argument("--split", default="train")
    parser.add_argument("--dataset", default="", help="dataset directory (default: the synthetic benchmark)")
    parser.add_argument("--checkpoint", default="")
    parser.add_argument("--mode", default="progress", choices=WALK_MODES)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cache-mb", type=float, default=2.0, help="the agent's cache_mb parameter")
    parser.add_argument("--out", type=Path, default=None, help="also write the readings as JSON")
    args = parser.parse_args(argv)

    settings = apply_loopback_env()
    environment = loopback_env(domain_id=int(settings["ROS_DOMAIN_ID"]))
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    from selfmon_ros.ros_messages import qos_profile

    logs = Path(tempfile.mkdtemp(prefix="selfmon_soak_"))
    agent_cmd = [
        sys.executable,
        "-m",
        "selfmon_ros.agent_node",
        "--ros-args",
        "-p",
        f"mode:={args.mode}",
        "-p",
        f"cache_mb:={float(args.cache_mb)}",
        "-p",
        f"threads:={args.threads}",
    ] + (["-p", f"checkpoint:={args.checkpoint}"] if args.checkpoint else [])
    max_steps = max_moves(10, args.mode)  # the agent's moves back and excursions count as steps of the sim
    sim_cmd = [
        sys.executable,
        "-m",
        "selfmon_ros.sim_node",
        "--ros-args",
        "-p",
        f"split:={args.split}",
        "-p",
        f"max_episodes:={args.episodes}",
        "-p",
        f"max_steps:={max_steps}",
        "-p",
        "exit_when_done:=true",
    ]
    if args.dataset:
        sim_cmd += ["-p", f"dataset_dir:={args.dataset}"]
    children = {}
    for name, command in (("agent", agent_cmd), ("sim", sim_cmd)):
        with (logs / f"{name}.log").open("wb") as log:
            children[name] = subprocess.Popen(command, env=environment, stdout=log, stderr=subprocess.STDOUT)
    print(f"soak_ros: {args.episodes} episodes of {args.split}, mode {args.mode}; node logs in {logs}", file=sys.stderr)

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("soak_ros", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    statuses: dict[str, int] = {}

    def on_result(message: String) -> None:
        status = episode_messages.parse_episode_result(message.data)["status"]
        statuses[status] = statuses.get(status, 0) + 1

    node.create_subscription(
        String, messages.TOPIC_EPISODE_RESULT, on_result, qos_profile(messages.TOPIC_EPISODE_RESULT)
    )
    readings: list[dict[str, float]] = []
    from tqdm import tqdm

    progress = tqdm(total=args.episodes, unit="episode", file=sys.stderr)
    started = last_result = time.monotonic()
    done = 0
    try:
        while done < args.episodes:
            executor.spin_once(timeout_sec=0.05)
            count = sum(statuses.values())
            if count > done:
                progress.update(count - done)
                done, last_result = count, time.monotonic()
                if done % args.every == 0 or done == args.episodes:
                    readings.append(
                        {
                            "episodes": done,
                            "seconds": round(time.monotonic() - started, 1),
                            **{f"{name}_mb": rss_kb(p.pid) / MB for name, p in children.items() if p.poll() is None},
                        }
                    )
            limit = START_TIMEOUT_S if done == 0 else STALL_TIMEOUT_S
            if time.monotonic() - last_result > limit:
                raise SystemExit(f"soak_ros: no result for {limit:g} s after {done} episodes; logs in {logs}")
            for name, process in children.items():
                if process.poll() is not None and done < args.episodes and name == "agent":
                    raise SystemExit(f"soak_ros: the agent exited with {process.returncode}; logs in {logs}")
    finally:
        progress.close()
        for process in children.values():
            if process.poll() is None:
                process.send_signal(2)
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)

    print(f"\n{done} episodes in {readings[-1]['seconds']:.0f} s, statuses {statuses}\n")
    print("| episodes | s | agent RSS MB | sim RSS MB |")
    print("|---:|---:|---:|---:|")
    for r in readings:
        print(
            f"| {r['episodes']} | {r['seconds']:.0f} | {r.get('agent_mb', float('nan')):.1f} | "
            f"{r.get('sim_mb', float('nan')):.1f} |"
        )
    base = next(r for r in readings if r["episodes"] >= args.warmup)
    last = [r for r in readings if "sim_mb" in r][-1]
    growth = {name: last[f"{name}_mb"] - base[f"{name}_mb"] for name in ("agent", "sim")}
    print(
        f"\ngrowth from episode {base['episodes']} to {last['episodes']}: agent {growth['agent']:+.1f} MB, "
        f"sim {growth['sim']:+.1f} MB (target: at most +5 MB each)"
    )
    if args.out is not None:
        args.out.write_text(json.dumps({"readings": readings, "statuses": statuses, "growth_mb": growth}, indent=1))
        print(f"soak_ros: wrote {args.out}", file=sys.stderr)
    return 0 if all(value <= 5.0 for value in growth.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
