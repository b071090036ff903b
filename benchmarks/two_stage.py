"""The two-stage table of a full run: its ``-rerank`` rows against the others, with the
two-stage O-CNN as the reference (docs/rerank.json; the README's "Two stages").

    .venv/bin/python benchmarks/two_stage.py runs/full3 --out docs/rerank.json
    .venv/bin/python benchmarks/two_stage.py --markdown docs/rerank.json   # RESULTS.md's tables

`ocnn bench --metric all --methods ...,ocnn-clcr-rerank,netvlad-rerank` scores the second
stage beside the single stage on the same queries, but compares every method with the
single-stage O-CNN. This reads the run's per-query rows (rows.npz) and writes, for each
condition, each of ``--methods`` with its intervals and its paired difference to the first
of them, in the format of `ocnn bench --metric recall-tolerance`'s results.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ocnn_cli.lab.bench.report import md, md_ci
from ocnn_cli.lab.bench.rows import ROWS_FILE, load_recall

METHODS = ("ocnn-clcr-rerank", "ocnn-clcr", "netvlad-rerank", "netvlad", "pixels")


def two_stage_payload(run: Path, methods: tuple[str, ...] = METHODS) -> dict:
    """The ``methods`` of the run in ``run`` (a `--metric all` output folder), each compared
    with the first, under every condition the run scored."""
    results = json.loads((run / "results.json").read_text())
    recall = load_recall(run / ROWS_FILE)
    out = {"metric": "recall-tolerance", "data": results["data"], "reference": methods[0],
           "conditions": [c.value for c in recall], "methods": []}
    for condition, rows in recall.items():
        by_name = {r.name: r for r in rows}
        missing = [m for m in methods if m not in by_name]
        if missing:
            raise SystemExit(f"{run / ROWS_FILE}: no {condition.value} rows of {missing[0]}")
        reference = by_name[methods[0]]
        out["methods"] += [by_name[m].to_dict(reference, rows=False) for m in methods]
    return out


def _flipped(d: dict) -> dict:
    """``versus_reference`` is the method minus the reference; the table reads the reverse."""
    return {"estimate": -d["estimate"], "low": -d["high"], "high": -d["low"]}


def markdown(payload: dict) -> str:
    """Per condition: each method's figures, then the reference minus each other method."""
    ref = payload["reference"]
    lines: list[str] = []
    for condition in payload["conditions"]:
        rows = [m for m in payload["methods"] if m["condition"] == condition]
        bins = " / ".join(f"{lo:g}-{hi:g}" for lo, hi in rows[0]["distance_bins_m"])
        lines += [f"{condition}:", "",
                  "| method | recall at e = 0 (%) | mean recall-tolerance (%) "
                  f"| recall at 0.5 m (%) | recall at 0.5 m by distance, {bins} m (%) "
                  "| rotation within 18 deg (%) | ms/query (median) |",
                  "|---|---|---|---|---|---|---|"]
        for m in rows:
            iv = m["intervals"]
            lines.append(
                f"| {m['name']} | {md_ci(iv['recall_tolerance'][0])} | "
                f"{md_ci(iv['mean_recall_tolerance'])} | "
                f"{md_ci(iv['recall_tolerance'][5])} | "
                f"{' / '.join(md(v) for v in m['recall_distance'])} | "
                f"{md(m.get('rotation_within_18deg'))} | "
                f"{m['speed']['median_ms']:.1f} |")
        heads = " | ".join(f"{lo:g}-{hi:g} m" for lo, hi in rows[0]["distance_bins_m"])
        lines += ["", f"| {ref} minus | e = 0 | mean | {heads} (recall at 0.5 m in each bin) |",
                  "|---|---|---|" + "---|" * len(rows[0]["distance_bins_m"])]
        for m in rows:
            if m["name"] == ref:
                continue
            vs = m["versus_reference"]
            cells = [md_ci(_flipped(d), signed=True) for d in (
                vs["recall_tolerance"][0], vs["mean_recall_tolerance"], *vs["recall_distance"])]
            lines.append(f"| {m['name']} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a `ocnn bench --metric all --out` folder")
    parser.add_argument("--methods", default=",".join(METHODS),
                        help="the reference first (default: %(default)s)")
    parser.add_argument("--out", type=Path, help="the JSON to write")
    parser.add_argument("--markdown", action="store_true",
                        help="print the tables of RUN, a JSON this wrote, instead")
    args = parser.parse_args()
    if args.markdown:
        print(markdown(json.loads(args.run.read_text())))
        return
    if args.out is None:
        parser.error("--out is required (or --markdown)")
    payload = two_stage_payload(args.run, tuple(args.methods.split(",")))
    args.out.write_text(json.dumps(payload, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
