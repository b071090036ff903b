"""The precision-recall benchmark for people: a rich table, Markdown, and the PNG of curves."""

from __future__ import annotations

from pathlib import Path

from rich.table import Table

COLUMNS = ("method", "score swept", "AP (%)", "recall at 99% (%)", "recall at 100% (%)",
           "shipped rule: precision / recall (%)", "recall at 99% vs O-CNN (points, 95%)")


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _cells(r: dict) -> list[str]:
    rule = r.get("rule")
    versus = r.get("versus_main")
    return [
        r["name"], r["score"], _pct(r["average_precision"]), _pct(r["recall_at"]["99"]),
        _pct(r["recall_at"]["100"]),
        "-" if rule is None else f"{_pct(rule['precision'])} / {_pct(rule['recall'])}",
        "-" if versus is None else (f"{100 * versus['difference']:+.1f} "
                                    f"[{100 * versus['low']:+.1f}, {100 * versus['high']:+.1f}]"),
    ]


def precision_recall_table(payload: dict) -> Table:
    p = payload["protocol"]
    table = Table(*COLUMNS, title=(
        f"Not in the map: precision-recall over {p['trials']} maps with one room left out "
        f"({p['rows']} answers; right = within {p['right_within_m']:g} m of the true place)"),
        title_justify="left")
    for r in payload["methods"]:
        table.add_row(*_cells(r))
    return table


def markdown_table(payload: dict) -> str:
    """The table in Markdown, the paired comparisons in words, and the methods left out."""
    from ocnn_cli.lab.bench.intervals import Interval
    from ocnn_cli.lab.bench.report import ordering

    lines = ["| " + " | ".join(COLUMNS) + " |", "|---" * len(COLUMNS) + "|"]
    lines += ["| " + " | ".join(_cells(r)) + " |" for r in payload["methods"]]
    lines.append("")
    for r in payload["methods"]:
        for v in (r.get("versus_main"), r.get("versus_score")):
            if v:
                lines.append("- " + ordering(v["against"], r["name"], Interval(
                    v["difference"], v["low"], v["high"]), "recall at 99% precision"))
    for name, reason in payload.get("left_out", {}).items():
        lines.append(f"\n{name} is left out: {reason}.")
    return "\n".join(lines) + "\n"


def plot_precision_recall(payload: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for r in payload["methods"]:
        style = "--" if r["score"] == "rule confidence" else "-"
        line, = ax.plot([100 * v for v in r["curve"]["recall"]],
                        [100 * v for v in r["curve"]["precision"]], style,
                        label=f"{r['name']} (AP {100 * r['average_precision']:.1f})")
        if r.get("rule"):
            ax.plot(100 * r["rule"]["recall"], 100 * r["rule"]["precision"], "o",
                    color=line.get_color(), ms=7, label=f"{r['name']}: shipped rule")
    ax.axhline(99, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("recall (%): answers within 1 m, of queries whose place is in the map")
    ax.set_ylabel("precision (%)")
    ax.set_xlim(0, 100)
    ax.set_ylim(50, 100.5)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title("Not in the map: one room left out at a time")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)
