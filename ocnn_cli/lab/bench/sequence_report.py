"""The sequence benchmark's table (`ocnn bench --metric sequence`)."""

from __future__ import annotations

from rich.table import Table

from ocnn_cli.lab.bench.sequence import KINDS


def _pct(value: dict) -> str:
    if value is None or value.get("estimate") is None:
        return "-"
    low, high = value.get("low"), value.get("high")
    span = "" if low is None else f" [{100 * low:.1f}, {100 * high:.1f}]"
    return f"{100 * value['estimate']:.1f}{span}"


def _diff(value: dict) -> str:
    if value is None or value.get("estimate") is None:
        return "-"
    low, high = value.get("low"), value.get("high")
    span = "" if low is None else f" [{100 * low:+.1f}, {100 * high:+.1f}]"
    return f"{100 * value['estimate']:+.1f}{span}"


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
                    table.add_row("", "", f"  {kind} - per-frame", _diff(minus["mean"]),
                                  _diff(minus["e0"]), _diff(minus["recall_at_99"]), "")
    return table
