"""The exit statuses every command of the project shares, and the wrapper that gives them.

0 done; 1 the run failed (problems found in the data, episodes that failed); 2 a usage or
configuration error (bad options, a missing or malformed file: the message names it);
130 interrupted (Ctrl-C). Nodes and every ``main`` use these, so scripts can rely on them.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from graph_sim.formats import FormatError

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
USAGE_ERRORS: tuple[type[BaseException], ...] = (FormatError, FileNotFoundError, KeyError, ValueError)


def run_command(prog: str, body: Callable[[], int | None]) -> int:
    """``body()``'s exit status; a usage error is one line naming what was wrong, exit 2."""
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
