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
