"""What each node reports on ``/diagnostics`` once a second (msg_docs/diagnostics.md).

:class:`NodeStats` is ROS-free (counts and a window of step latencies); :func:`diagnostic_msg`
builds the ``diagnostic_msgs/DiagnosticArray`` the standard ``/diagnostics`` tools read
(rqt_robot_monitor, Foxglove's diagnostics panel).
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Mapping

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

LATENCY_WINDOW = 1000  # the last steps the percentiles are taken over
REPORT_PERIOD_S = 1.0


class NodeStats:
    """Counts and the latencies of the last :data:`LATENCY_WINDOW` steps."""

    def __init__(self, *reported: str) -> None:
        """``reported``: counts shown from the first report on, zero or not."""
        self.counts: Counter[str] = Counter(dict.fromkeys(reported, 0))
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._rejected_reported = 0

    def step(self, seconds: float) -> None:
        self._latencies.append(seconds)

    def values(self) -> dict[str, str]:
        """Step latency p50 and p95 in milliseconds (empty before the first step) and every count."""
        window = np.array(self._latencies) * 1e3
        latency = {"step_latency_p50_ms": "", "step_latency_p95_ms": ""}
        if len(window):
            latency = {f"step_latency_p{q}_ms": f"{np.percentile(window, q):.3f}" for q in (50, 95)}
        return {**latency, **{name: str(count) for name, count in sorted(self.counts.items())}}

    def newly_rejected(self) -> int:
        """Messages rejected since the last call (a WARN report when there are any)."""
        fresh = self.counts["messages_rejected"] - self._rejected_reported
        self._rejected_reported = self.counts["messages_rejected"]
        return fresh


def diagnostic_msg(
    name: str, stats: NodeStats, summary: str, extra: Mapping[str, str], stamp: object
) -> DiagnosticArray:
    """One status for the node ``name``: OK, or WARN when messages were rejected since the last report."""
    fresh = stats.newly_rejected()
    level = DiagnosticStatus.WARN if fresh else DiagnosticStatus.OK
    message = f"{summary}; {fresh} message(s) rejected in the last report period" if fresh else summary
    values = [KeyValue(key=k, value=v) for k, v in {**stats.values(), **extra}.items()]
    status = DiagnosticStatus(
        level=level, name=f"selfmon_ros: {name}", message=message, hardware_id=name, values=values
    )
    return DiagnosticArray(header=Header(stamp=stamp), status=[status])
