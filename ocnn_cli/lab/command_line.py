"""The `ocnn` command line a run is recorded with (in its checkpoint's card).

One rule for every training command: the command's words, then every setting spelled out
as ``--name value`` in the order the command declares them, so that the card reproduces
the run even when the defaults change.
"""

from __future__ import annotations

import shlex
from collections.abc import Iterable, Mapping, Sequence

import click


def command_line(words: Sequence[str], settings: Mapping[str, object]) -> str:
    """``ocnn WORDS --a-setting VALUE ...``: ``{"queries_per_batch": 4}`` -> ``--queries-per-batch
    4``; a None setting is left out, a boolean is its flag or nothing."""
    parts = ["ocnn", *words]
    for name, value in settings.items():
        flag = "--" + name.replace("_", "-")
        if value is None or value is False:
            continue
        parts += [flag] if value is True else [flag, str(value)]
    return shlex.join(parts)


def parsed_settings(ctx: click.Context, leave_out: Iterable[str] = ("quiet",)) -> dict:
    """A command's parsed options, in the order it declares them (``leave_out`` left out)."""
    skip = set(leave_out)
    return {p.name: ctx.params[p.name] for p in ctx.command.params
            if p.name in ctx.params and p.name not in skip}
