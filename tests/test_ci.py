"""`.ci/run` (and `make test` under it) fails when no test ran, and passes when tests pass.

The CI entry point is run for real on a copy of the project's Makefile, pyproject.toml and
.ci/ beside a test folder made here, with `.venv/bin/python` standing for this interpreter,
so that a change to any of the three (an `|| true`, a `-m` that deselects everything
silently, a `--suppress-no-test-exit-code`) that lets CI pass with nothing run fails here.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")


def _project_with_tests(tmp_path: Path, tests: dict[str, str]) -> Path:
    project = tmp_path / "project"
    project.mkdir()
    shutil.copy(ROOT / "Makefile", project / "Makefile")
    shutil.copy(ROOT / "pyproject.toml", project / "pyproject.toml")
    shutil.copytree(ROOT / ".ci", project / ".ci")
    (project / "tests").mkdir()
    for name, text in tests.items():
        (project / "tests" / name).write_text(text)
    bin_dir = project / ".venv" / "bin"
    bin_dir.mkdir(parents=True)
    python = bin_dir / "python"
    python.write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    python.chmod(0o755)
    (project / ".venv" / ".installed").touch()  # newer than pyproject.toml: no install
    return project


def _ci(project: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTEST_ADDOPTS", "MAKEFLAGS")}
    return subprocess.run([str(project / ".ci" / "run")], cwd=project, capture_output=True,
                          text=True, env=env, timeout=120)


PASSING = "def test_one():\n    assert 1 + 1 == 2\n"
SLOW_ONLY = "import pytest\n\n\n@pytest.mark.slow\ndef test_slow():\n    pass\n"


def test_ci_passes_when_its_tests_pass(tmp_path: Path) -> None:
    done = _ci(_project_with_tests(tmp_path, {"test_one.py": PASSING}))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "1 passed" in done.stdout


@pytest.mark.parametrize("tests", [{}, {"test_slow.py": SLOW_ONLY}],
                         ids=["no-tests", "all-deselected-as-slow"])
def test_ci_fails_when_no_test_ran(tmp_path: Path, tests: dict[str, str]) -> None:
    done = _ci(_project_with_tests(tmp_path, tests))
    assert done.returncode != 0, done.stdout + done.stderr


def test_ci_fails_when_a_test_fails(tmp_path: Path) -> None:
    failing = PASSING + "\n\ndef test_two():\n    assert 1 + 1 == 3\n"
    done = _ci(_project_with_tests(tmp_path, {"test_two.py": failing}))
    assert done.returncode != 0 and "1 failed" in done.stdout, done.stdout + done.stderr
