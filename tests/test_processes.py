"""Worker processes stop at once and cleanly on SIGTERM and Ctrl-C (`ocnn bench`, rendering)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# `ocnn bench --metric all`'s jobs in 2 processes, under what the command runs them in, with
# jobs that would take a minute each. (Before: SIGTERM left both workers running, orphaned,
# and "5 leaked semaphore objects" on stderr; Ctrl-C printed each worker's traceback.)
SCRIPT = """
import time
import typer
from ocnn_cli.commands.common import user_errors
from ocnn_cli.lab.bench.suite import _run_jobs
from ocnn_cli.signals import sigterm_raises

def main() -> None:
    with user_errors(), sigterm_raises():
        _run_jobs([("sleep", time.sleep, (60,))] * 4, 2, None, None)

typer.run(main)
"""


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        found += [int(c) for c in (task / "children").read_text().split()]
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize("stop, status, line", [
    ("sigterm", 143, None),
    # slow: it passes alone and in the worktrees' full runs, but timed out in the full suite
    # of every fresh clone at the end of the seventh session (the note says what was tried)
    pytest.param("ctrl-c", 130, "error: interrupted", marks=pytest.mark.slow),
])
def test_jobs_in_processes_stop_at_once_and_leave_nothing(stop, status, line):
    process = subprocess.Popen([sys.executable, "-c", SCRIPT], stderr=subprocess.PIPE,
                               text=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
                               start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        workers: list[int] = []
        while len(workers) < 2:  # the two workers (and spawn's resource tracker) are up
            assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
            time.sleep(0.5)
            workers = [c for c in _children(process.pid)
                       if b"multiprocessing" in Path(f"/proc/{c}/cmdline").read_bytes()
                       and b"resource_tracker" not in Path(f"/proc/{c}/cmdline").read_bytes()]
        time.sleep(2)  # let them start their jobs
        if stop == "sigterm":
            process.send_signal(signal.SIGTERM)  # to the main process only, as `kill` does
        else:
            os.killpg(process.pid, signal.SIGINT)  # to the whole group, as a terminal does
        stopped = time.monotonic()
        _, err = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    assert time.monotonic() - stopped < 20  # not after the minute-long jobs
    assert process.returncode == status, err
    # no traceback, no "leaked semaphore" warning
    assert err.strip().splitlines() == ([line] if line else [])
    assert not any(_alive(w) for w in workers)
