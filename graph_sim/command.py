"""The exit statuses every command of the project shares, and the wrapper that gives them.

0 done; 1 the run failed (problems found in the data, episodes that failed); 2 a usage or
configuration error (bad options, a missing or malformed file: the message names it);
130 interrupted (Ctrl-C). Every command's ``main`` uses these, so scripts can rely on them.
Nodes use 0 and 2 alike, but Ctrl-C is a node's normal stop and exits 0, as ros2/examples'
nodes do (a launch file, or ``evaluate``, reads any other code as a crash).
"""

from __future__ import annotations

import atexit
import functools
import gc
import sys
from collections.abc import Callable

from graph_sim.formats import FormatError

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
USAGE_ERRORS: tuple[type[BaseException], ...] = (FormatError, FileNotFoundError, KeyError, ValueError)


@functools.cache  # registered once per process
def skip_collection_at_exit() -> None:
    """Freeze every object the garbage collector tracks once the interpreter starts to exit.

    Its final collection then does not walk them: with torch loaded that walk took 0.7-0.9 s
    of every command's and node's exit on a 2-core machine, time a user (and evaluate,
    waiting for its nodes) spends waiting. Bags, files and ROS contexts are closed
    explicitly before; only cyclic garbage left at exit goes uncollected, for the OS to free.
    """
    atexit.register(gc.freeze)


def run_command(prog: str, body: Callable[[], int | None]) -> int:
    """``body()``'s exit status; a usage error is one line naming what was wrong, exit 2."""
    skip_collection_at_exit()
    try:
        status = body()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except USAGE_ERRORS as error:
        message = error.args[0] if isinstance(error, KeyError) and error.args else error
        print(f"{prog}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_OK if status is None else status
