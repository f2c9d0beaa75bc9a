#!/usr/bin/env bash
# The project's test command: set up .venv, keep DDS on loopback, run the whole suite.
# Extra arguments go to pytest (e.g. `scripts/test.sh -k layout -x`).
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."

scripts/setup_env.sh
# shellcheck source=scripts/ros_env.sh
source scripts/ros_env.sh

PYTEST_NO_TESTS_COLLECTED=5

status=0
.venv/bin/python -m pytest tests -q "$@" || status=$?
if [ "$status" -eq "$PYTEST_NO_TESTS_COLLECTED" ]; then
    echo "test.sh: pytest collected no tests; an empty suite means the suite is broken." >&2
    exit 1
fi
exit "$status"
