"""The sequence benchmark's table (`ocnn bench --metric sequence`)."""

from __future__ import annotations

from rich.table import Table

from ocnn_cli.lab.bench.sequence import KINDS


def _pct(value: dict | None, signed: bool = False) -> str:
    """A share in percent with its interval (``signed``: a difference, in points)."""
    if value is None or value.get("estimate") is None:
        return "-"
    form = "+.1f" if signed else ".1f"
    low, high = value.get("low"), value.get("high")
    span = "" if low is None else f" [{100 * low:{form}}, {100 * high:{form}}]"
    return f"{100 * value['estimate']:{form}}{span}"


def sequence_table(payload: dict) -> Table:
    """Per method, condition and kind: recall-tolerance (mean, e = 0), recall at 99%
    precision, frames to recover after a kidnap, and the filtered minus per frame."""
    table = Table("method", "condition", "answers", "mean recall-tol. (%)", "e = 0 (%)",
                  "recall @ 99% prec. (%)", "kidnap: frames (median / p90)",
                  title="Walks at 5 Hz: per-frame answers against the track's filter "
                        "(95% intervals over walks; differences paired)",
                  title_justify="left")
    for name, method in payload["methods"].items():
        for condition, result in method["conditions"].items():
            for kind in KINDS:
                entry = result["kinds"][kind]
                recovery = entry["recovery_frames"]
                table.add_row(name, condition, kind, _pct(entry["mean"]), _pct(entry["e0"]),
                              _pct(entry["recall_at_99"]),
                              "-" if recovery["median"] is None else
                              f"{recovery['median']:.0f} / {recovery['p90']:.0f}")
                if "minus_per_frame" in entry:
                    minus = entry["minus_per_frame"]
                    table.add_row("", "", f"  {kind} - per-frame", _pct(minus["mean"], True),
                                  _pct(minus["e0"], True), _pct(minus["recall_at_99"], True),
                                  "")
    return table
