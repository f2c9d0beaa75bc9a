"""What the ablation trains and decodes: its rows, the paper's claims, the decoding settings, run names.

Shared by the runner (:mod:`selfmon_ros.agent.ablation`) and its tables
(:mod:`selfmon_ros.agent.ablation_report`).
"""

from __future__ import annotations

from dataclasses import dataclass

from selfmon_ros.agent.modes import ROLLBACK_WIDTH

SPLITS = ("val_seen", "val_unseen")


@dataclass(frozen=True)
class TrainedRow:
    name: str
    run: str  # directory name under --runs
    overrides: tuple[str, ...]  # --set KEY=VALUE pairs over the compact preset


TRAINED = (  # in training order: the rows the others are compared with first
    TrainedRow("+ progress monitor", "selfmon", ("arch=selfmon", "progress_monitor=true")),
    TrainedRow("co-grounding", "cogrounding", ("arch=selfmon", "progress_monitor=false")),
    TrainedRow("baseline (follower)", "follower", ("arch=follower",)),
    TrainedRow("vision-blind", "vision_blind", ("arch=follower", "use_vision=false")),
    TrainedRow("language-blind", "language_blind", ("arch=follower", "use_language=false")),
)
# The orderings the paper reports, each (the row it improves on, the row): tested pairwise.
CLAIMS = (
    ("baseline (follower)", "co-grounding"),
    ("co-grounding", "+ progress monitor"),
    ("+ progress monitor", "+ progress inference (text rule)"),
    ("+ progress monitor", "+ progress inference (rollback)"),
    ("beam w/o PM", "beam + PM"),
)
# (row name, run, inference mode)
EVALUATED = (
    ("vision-blind", "vision_blind", "greedy"),
    ("language-blind", "language_blind", "greedy"),
    ("baseline (follower)", "follower", "greedy"),
    ("co-grounding", "cogrounding", "greedy"),
    ("+ progress monitor", "selfmon", "greedy"),
    ("+ progress inference (text rule)", "selfmon", "progress"),  # walk back when the estimate falls
    ("+ progress inference (rollback)", "selfmon", "rollback"),  # the released code's beam of 5 (agent/rollback.py)
    ("beam w/o PM", "cogrounding", "beam"),
    ("beam + PM", "selfmon", "beam"),
)


@dataclass(frozen=True)
class Decoding:
    """How the inference-only rows decode (the command's --beam-size, --progress-margin, --rollback-width)."""

    beam_size: int = 15  # the paper's
    progress_margin: float = 0.0  # the text's rule: walk back at any fall of the estimate
    rollback_width: int = ROLLBACK_WIDTH  # the released code's beam of 5

    def describe(self) -> str:
        return (
            f"beam rows with {self.beam_size} beams, rollback with {self.rollback_width} candidates, "
            f"the text rule with margin {self.progress_margin:g}"
        )


DEFAULT_DECODING = Decoding()


def run_name(run: str, seed: int) -> str:
    """Seed 0 keeps the plain name, so a one-seed report and its runs stay where they were."""
    return run if seed == 0 else f"{run}_s{seed}"
