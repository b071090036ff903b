"""Every command's `--help` shows each option's default and its whole help text.

Typer renders help as rich markup, which ate bracketed texts ("Map directory [default: ...]."
showed as "Map directory ."); defaults that are not a value (None: "the recipe's") are given
as ``show_default`` strings instead.
"""

from __future__ import annotations

import re

import pytest
from typer.testing import CliRunner

from ocnn_cli.cli import COMMANDS, app, load_command

WIDE = {"COLUMNS": "2000", "TERMINAL_WIDTH": "2000"}  # one line an option, nothing wrapped
# Options without a default that click cannot mark required: `ocnn train --out` is required
# unless a baseline subcommand (`ocnn train netvlad --out ...`) is named; its help says so.
NO_DEFAULT = {("train", "--out")}


def _commands() -> list[tuple[list[str], object]]:
    """(words after `ocnn`, command) of every command and subcommand (typer's own click, so
    told apart by what they hold rather than by class)."""
    found = []
    pending = [([name], load_command(name)) for name in COMMANDS]
    while pending:
        words, command = pending.pop(0)
        found.append((words, command))
        if hasattr(command, "commands"):
            pending += [([*words, name], sub) for name, sub in command.commands.items()]
    return found


def _rows(output: str) -> dict[str, str]:
    """An option's first name -> its row of the help's Options panel."""
    rows = {}
    for line in output.splitlines():
        match = re.match(r"[│|]\s+(?:\*\s+)?(--[\w-]+)", line)
        if match:
            rows[match.group(1)] = line
    return rows


def _plain(help_text: str) -> str:
    """What rich shows of a help text: escaped brackets lose their backslash."""
    return " ".join(help_text.replace("\\[", "[").split())


COMMAND_LINES = _commands()


@pytest.mark.parametrize("words, command", COMMAND_LINES,
                         ids=[" ".join(words) for words, _ in COMMAND_LINES])
def test_help_shows_each_options_default_and_its_whole_text(words, command):
    result = CliRunner().invoke(app, [*words, "--help"], env=WIDE, prog_name="ocnn")
    assert result.exit_code == 0, result.output
    rows = _rows(result.output)
    problems = []
    for param in command.params:
        if param.param_type_name != "option" or param.name == "help":
            continue
        name = max(param.opts, key=len)
        row = " ".join((rows.get(name) or rows.get(param.opts[0]) or "").split())
        if not row:
            problems.append(f"{name}: missing")
            continue
        if param.help and _plain(param.help) not in row:
            problems.append(f"{name}: help text lost: {row}")
        exempt = param.required or (param.is_flag and not param.secondary_opts) \
            or (" ".join(words), name) in NO_DEFAULT  # a flag is off unless given
        if not exempt and "[default: " not in row:
            problems.append(f"{name}: no default shown: {row}")
    assert not problems, f"ocnn {' '.join(words)} --help:\n" + "\n".join(problems)
