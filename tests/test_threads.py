"""Thread count is the caller's: `ocnn --threads N` (or OCNN_THREADS) sets it once at start-up,
and loading a model leaves it alone."""

from __future__ import annotations

import pytest
import torch
from typer.testing import CliRunner

from ocnn_cli.cli import app


@pytest.fixture
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_threads_option_and_environment_set_the_count(restore_threads):
    runner = CliRunner()
    assert runner.invoke(app, ["--threads", "2", "world", "list"]).exit_code == 0
    assert torch.get_num_threads() == 2
    assert runner.invoke(app, ["world", "list"], env={"OCNN_THREADS": "3"}).exit_code == 0
    assert torch.get_num_threads() == 3
    bad = runner.invoke(app, ["--threads", "0", "world", "list"])
    assert bad.exit_code == 2 and "--threads" in bad.output


def test_loading_an_embedder_leaves_the_thread_count_alone(restore_threads):
    from ocnn_cli.descriptors import load_embedder

    torch.set_num_threads(2)
    load_embedder("ocnn-clcr")
    load_embedder("netvlad")
    assert torch.get_num_threads() == 2


def test_a_command_without_networks_does_not_import_torch():
    """`--threads` reaches torch through OMP_NUM_THREADS, so `world list` never loads it."""
    import subprocess
    import sys

    code = (
        "import sys\nfrom typer.testing import CliRunner\nfrom ocnn_cli.cli import app\n"
        "assert CliRunner().invoke(app, ['--threads', '1', 'world', 'list']).exit_code == 0\n"
        "print('torch' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


@pytest.mark.parametrize("policy", [None, "ACTIVE"])
def test_openmp_threads_sleep_when_idle_unless_told_otherwise(policy):
    """Spinning OpenMP threads took the busy cores from the ones with work: `--threads 2`
    ran a query 10x slower than one thread (benchmarks/threads.py). GNU OpenMP prints the
    spin count it uses (OMP_DISPLAY_ENV): 0 is passive; a policy set by the user stays."""
    import os
    import subprocess
    import sys

    code = (
        "from typer.testing import CliRunner\nfrom ocnn_cli.cli import app\n"
        "assert CliRunner().invoke(app, ['--threads', '2', 'world', 'list']).exit_code == 0\n"
        "import torch, faiss\nprint(float((torch.ones(64, 64) @ torch.ones(64, 64)).sum()))"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    env["OMP_DISPLAY_ENV"] = "VERBOSE"
    if policy:
        env["OMP_WAIT_POLICY"] = policy
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, env=env)
    assert done.returncode == 0, done.stderr
    counts = [line.split("=")[1].strip() for line in done.stderr.splitlines()
              if line.strip().startswith("GOMP_SPINCOUNT")]
    assert counts, done.stderr  # torch's OpenMP, and FAISS's own copy where it has one
    assert all(c == "'0'" for c in counts) if policy is None else "'0'" not in counts
