#!/usr/bin/env python3
"""Open a report's index.html (``evaluate --report DIR``) in headless Chromium and screenshot it.

Runs Debian's ``chromium`` (``apt-get install chromium``) with a fresh profile in a
temporary directory, no network services (no sync, component updates or background
networking), on the page's ``file://`` URL, and prints where the screenshot went.
``--sort KEY[:desc]`` opens the page as ``index.html#sort=KEY`` (the page's own sorting
script, as a click on that column's header) and also prints the rows' order as the
browser left it, read from its ``--dump-dom``.

    .venv/bin/python scripts/screenshot_report.py /tmp/report_out [--out shot.png] [--sort success:desc]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

PROG = "screenshot_report"
BROWSERS = ("chromium", "chromium-browser", "google-chrome")
DEFAULT_WINDOW = "1400,1000"
DEFAULT_TIMEOUT_S = 90.0
SCREENSHOT_NAME = "screenshot.png"
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def find_browser(name: str | None) -> str:
    """The browser executable: the one named, else the first of BROWSERS on PATH."""
    for candidate in [name] if name else BROWSERS:
        found = shutil.which(candidate) if candidate else None
        if found:
            return found
    wanted = name or " or ".join(BROWSERS)
    raise FileNotFoundError(f"no {wanted} on PATH; install Debian's chromium (apt-get install -y chromium)")


def browser_command(browser: str, profile: Path, url: str, window: str, extra: Sequence[str]) -> list[str]:
    return [
        browser,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={profile}",
        f"--window-size={window}",
        *extra,
        url,
    ]


def run_browser(command: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    """Run the browser in a session of its own; on a timeout its whole process group is killed."""
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        out, err = process.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
        raise TimeoutError(f"{command[0]} did not finish within {timeout_s:.0f} s") from None
    return subprocess.CompletedProcess(command, process.returncode, out, err)


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()[:24]
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG")
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def row_order(dom: str) -> list[tuple[str, str]]:
    """(instr_id, success cell) of every episode row, in the order of the dumped DOM."""
    rows = re.findall(r'<tr class="(?:ok|fail)">(.*?)</tr>', dom, flags=re.S)
    order = []
    for row in rows:
        first = re.search(r"<td>(.*?)</td>", row)
        success = re.search(r'<td class="success"[^>]*>(.*?)</td>', row)
        order.append((first.group(1) if first else "?", success.group(1) if success else "?"))
    return order


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("report", type=Path, help="the report directory, or its index.html")
    parser.add_argument("--out", type=Path, help=f"screenshot file (default: REPORT/{SCREENSHOT_NAME})")
    parser.add_argument("--window-size", default=DEFAULT_WINDOW, help=f"W,H in pixels (default {DEFAULT_WINDOW})")
    parser.add_argument("--sort", metavar="KEY[:desc]", help="open the page sorted by a column (e.g. success:desc)")
    parser.add_argument("--browser", help=f"browser executable (default: the first of {', '.join(BROWSERS)})")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds per browser run")
    args = parser.parse_args(argv)

    index = args.report / "index.html" if args.report.is_dir() else args.report
    if not index.is_file():
        print(f"{PROG}: error: {index}: no such file (give a report directory or its index.html)", file=sys.stderr)
        return EXIT_USAGE
    if not re.fullmatch(r"\d+,\d+", args.window_size):
        print(f"{PROG}: error: --window-size must be W,H in pixels, got {args.window_size!r}", file=sys.stderr)
        return EXIT_USAGE
    if args.sort is not None and not re.fullmatch(r"[a-z_]+(:desc)?", args.sort):
        print(f"{PROG}: error: --sort must be KEY or KEY:desc, got {args.sort!r}", file=sys.stderr)
        return EXIT_USAGE
    try:
        browser = find_browser(args.browser)
    except FileNotFoundError as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    out = (args.out or index.parent / SCREENSHOT_NAME).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.unlink(missing_ok=True)
    url = index.resolve().as_uri() + (f"#sort={args.sort}" if args.sort else "")

    with tempfile.TemporaryDirectory(prefix="screenshot-profile-") as profile:
        try:
            shot = run_browser(
                browser_command(browser, Path(profile) / "p", url, args.window_size, [f"--screenshot={out}"]),
                args.timeout,
            )
            dom = None
            if args.sort:
                dump = browser_command(browser, Path(profile) / "d", url, args.window_size, ["--dump-dom"])
                dom = run_browser(dump, args.timeout).stdout
        except (TimeoutError, OSError) as error:
            print(f"{PROG}: error: {error}", file=sys.stderr)
            return EXIT_FAILED
    if not out.is_file():
        tail = "\n".join(shot.stderr.strip().splitlines()[-5:])
        print(f"{PROG}: error: {browser} (exit {shot.returncode}) wrote no {out}:\n{tail}", file=sys.stderr)
        return EXIT_FAILED
    width, height = png_size(out)
    print(f"{PROG}: wrote the screenshot {out} ({width}x{height} px) of {url}")
    if dom is not None:
        order = row_order(dom)
        if not order:
            print(f"{PROG}: error: the dumped page of {url} has no episode rows", file=sys.stderr)
            return EXIT_FAILED
        shown = ", ".join(f"{instr_id} ({success})" for instr_id, success in order)
        print(f"{PROG}: rows after #sort={args.sort}, instr_id (success): {shown}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
