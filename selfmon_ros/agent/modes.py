"""The decoding modes and how far a walk of each may go, without torch.

Kept apart from :mod:`selfmon_ros.agent.decoding` so that ``evaluate`` and the nodes'
parameter checks can name a mode and size the sim's ``max_steps`` before torch is imported
(seconds of a run's start-up).
"""

from __future__ import annotations

GREEDY, PROGRESS, BEAM, ROLLBACK = "greedy", "progress", "beam", "rollback"
MODES = (GREEDY, PROGRESS, BEAM, ROLLBACK)
WALK_MODES = (GREEDY, PROGRESS, ROLLBACK)  # the modes that decode one walk at a time (beam search needs the world)
ROLLBACK_WIDTH = 5  # the released code's beam size for progress inference


def max_moves(max_steps: int, mode: str, max_backtracks: int | None = None, width: int = ROLLBACK_WIDTH) -> int:
    """The most moves a walk of ``mode`` makes: ``max_steps``, plus a move there and back per
    backtrack of progress inference (``max_backtracks`` None: ``max_steps`` of them).

    ``rollback`` (``width`` candidates): its first move is never walked back; after that, one
    viewpoint may cost a move there and back per candidate and one more after a rollback.
    """
    if mode == ROLLBACK:
        return max_steps + (2 * width if width > 1 else 0) * max(max_steps - 1, 0)
    backtracks = max_steps if max_backtracks is None else max_backtracks
    return max_steps + (2 * backtracks if mode == PROGRESS else 0)


def check_decoding(
    mode: str,
    has_progress_monitor: bool,
    max_backtracks: int,
    progress_margin: float,
    rollback_width: int,
    modes: tuple[str, ...] = MODES,
    what: str = "inference",
) -> None:
    """The decoding options, checked in one place for every caller that decodes; ``what`` names its modes."""
    if mode not in modes:
        raise ValueError(f"unknown {what} mode {mode!r}; choose one of {modes}")
    if mode in (PROGRESS, ROLLBACK) and not has_progress_monitor:
        raise ValueError("progress inference needs a progress monitor (arch 'selfmon' with progress_monitor=True)")
    if max_backtracks < 0:
        raise ValueError(f"max_backtracks must be >= 0, got {max_backtracks}")
    if not progress_margin >= 0.0:
        raise ValueError(f"progress_margin must be >= 0, got {progress_margin}")
    if rollback_width < 1:
        raise ValueError(f"rollback_width must be >= 1, got {rollback_width}")
