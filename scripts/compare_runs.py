"""Is one decoded run better than another? Paired bootstrap of ΔSR and ΔSPL between two `agent eval` outputs.

    python scripts/compare_runs.py BEFORE/val_unseen/greedy_final.json AFTER/val_unseen/greedy_final.json \
        [--dataset DIR] [--split val_unseen]

Both files must hold the same episodes (the split's); the difference is AFTER - BEFORE, with
the 95% percentile interval of selfmon_ros.agent.significance.paired_bootstrap.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from graph_sim import dataset, formats, metrics  # noqa: E402
from selfmon_ros.agent import significance  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    dataset.add_dataset_arguments(parser)
    args = parser.parse_args()
    paths = dataset.dataset_from_args(args)
    episodes = formats.expand_instructions(paths.load_episodes())
    world = paths.load_world(episodes)
    scored = [metrics.score_walks(formats.load_submission(p), episodes, world) for p in (args.before, args.after)]
    ids = sorted(scored[0])
    if sorted(scored[1]) != ids:
        print(f"{args.before} and {args.after} hold different episodes", file=sys.stderr)
        return 2
    print(f"{args.after} against {args.before}: {len(ids)} episodes")
    for name in ("success", "spl"):
        before, after = ([getattr(s[i], name) for i in ids] for s in scored)
        delta = significance.paired_bootstrap(before, after)
        verdict = "real" if delta.excludes_zero else "not real"
        print(f"delta {name}: {delta.text(signed=True)} ({verdict}: 95% paired bootstrap over episodes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
