#!/usr/bin/env bash
# Create (or reuse) .venv with Python 3.11, install the pinned requirements and this
# package (editable, so `python -m graph_sim` and the console scripts run the checkout).
# Idempotent: a stamp in .venv records a hash of the install inputs, and a repeat run with
# unchanged inputs skips pip entirely.
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."

REQUIRED_PYTHON="3.11"
VENV=".venv"
STAMP="$VENV/.selfmon_setup_stamp"
INSTALL_INPUTS=(requirements.txt setup.py setup.cfg package.xml)

python_version() {  # prints MAJOR.MINOR of the given interpreter, or nothing
    "$1" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")' 2>/dev/null || true
}

if [ -x "$VENV/bin/python" ]; then
    venv_version="$(python_version "$VENV/bin/python")"
    if [ "$venv_version" != "$REQUIRED_PYTHON" ]; then
        echo "setup_env.sh: $VENV has Python '${venv_version:-unknown}', need $REQUIRED_PYTHON" \
             "(the ROS 2 Jazzy wheels are cp311); remove $VENV and rerun." >&2
        exit 1
    fi
else
    base_python=""
    for candidate in python3.11 python3; do
        if command -v "$candidate" >/dev/null 2>&1 \
           && [ "$(python_version "$candidate")" = "$REQUIRED_PYTHON" ]; then
            base_python="$candidate"
            break
        fi
    done
    if [ -z "$base_python" ]; then
        echo "setup_env.sh: need Python $REQUIRED_PYTHON (python3.11, or python3 being 3.11);" \
             "found python3 = '$(python_version python3)'." >&2
        exit 1
    fi
    echo "setup_env.sh: creating $VENV with $(command -v "$base_python")"
    "$base_python" -m venv "$VENV"
fi

inputs_hash="$(cat "${INSTALL_INPUTS[@]}" | sha256sum | cut -d' ' -f1)"
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$inputs_hash" ]; then
    echo "setup_env.sh: $VENV up to date"
    exit 0
fi

rm -f "$STAMP"
"$VENV/bin/python" -m pip install --upgrade pip
"$VENV/bin/python" -m pip install -r requirements.txt
# Dependencies come from requirements.txt (pinned) above, so none are resolved here; the
# venv's own setuptools builds the editable install (no download of a build backend).
"$VENV/bin/python" -m pip install --no-deps --no-build-isolation -e .
echo "$inputs_hash" > "$STAMP"
echo "setup_env.sh: $VENV ready"
