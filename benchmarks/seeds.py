"""Checkpoints scored side by side on one split, with paired intervals: the lever choices on
the validation split and the seed table on the evaluation split (issue 23).

    .venv/bin/python benchmarks/seeds.py --data SPLIT \\
        --method ocnn-s0=runs/h23/ocnn-clcr-s0.safetensors \\
        --method netvlad-s0=runs/h23/netvlad-s0.safetensors \\
        [--method ocnn-s0-rerank=runs/h23/ocnn-clcr-s0.safetensors:auto] \\
        --pair ocnn-s0:netvlad-s0 [--pair ...] [--workers 2] [--cache DIR] [--out JSON]

Each method runs through the bench's own map and query path (`EmbeddingMethod`: a real map,
`Localizer.query`, single stage unless ``:auto`` asks for the product's second stage), under
every condition the split holds, one process a method, one thread each. For each method and
condition it prints the mean recall-tolerance and the exact recall (e = 0) with their 95%
intervals, and for each ``--pair A:B`` the paired difference A - B on the same queries
(queries resampled within scenes: `MethodResult.difference_to`, as the bench). ``--cache``
keeps each method's scored queries, keyed by its label, weights and split, so that a rerun
with more pairs scores nothing again. ``--rows RUN/rows.npz`` takes methods already scored by
a `ocnn bench --metric all` run instead (``--method NAME``, bare, names one of its methods):
the ablation's and the two stages' paired differences in docs/RESULTS.md are read so.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from ocnn_cli.lab.bench.recall import Condition, MethodResult, split_conditions
from ocnn_cli.lab.bench.rows import load_recall, save_rows


def _parse_method(text: str) -> tuple[str, str, str]:
    label, _, spec = text.partition("=")
    path, _, rerank = spec.partition(":")
    if not label:
        raise SystemExit(f"--method {text!r}: give LABEL=CHECKPOINT[:auto] (or, with --rows, "
                         "a method of the run)")
    return label, path, rerank or "none"


def _key(label: str, path: str, rerank: str, data: Path) -> str:
    weights = Path(path).with_suffix(".safetensors")
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()[:16] if weights.exists() else path
    return hashlib.sha256(f"{label}|{digest}|{rerank}|{data.resolve()}".encode()).hexdigest()[:20]


def _score(label: str, path: str, rerank: str, data: Path) -> dict[Condition, MethodResult]:
    from ocnn_cli.descriptors import load_embedder
    from ocnn_cli.lab.bench.methods import EmbeddingMethod
    from ocnn_cli.lab.bench.recall import evaluate_conditions
    from ocnn_cli.threads import limit_threads

    limit_threads(1)
    method = EmbeddingMethod(label, load_embedder(path), rerank)
    results = evaluate_conditions(method, data, split_conditions(data),
                                  on_scene=lambda s: print(f"  {label}: {s}", flush=True))
    return results


def _figures(result: MethodResult, reference: MethodResult | None = None) -> dict:
    if reference is None:
        intervals = result.intervals()
    else:
        intervals = result.difference_to(reference)
    return {"mean": intervals.mean_recall_tolerance.to_dict(),
            "e0": intervals.recall_tolerance[0].to_dict()}


def _text(interval: dict, sign: str = "") -> str:
    return (f"{interval['estimate']:{sign}.1f} [{interval['low']:{sign}.1f}, "
            f"{interval['high']:{sign}.1f}]")


def _percent(interval: dict) -> dict:
    return {k: None if v is None else 100 * v for k, v in interval.items()}


def _from_rows(rows: Path, methods: list[tuple[str, str, str]]
               ) -> dict[str, dict[Condition, MethodResult]]:
    """The ``methods`` (bare names) as a full run scored them, from its rows.npz."""
    scored = load_recall(rows)
    results = {}
    for label, path, _ in methods:
        found = {c: next((r for r in rs if r.name == label), None) for c, rs in scored.items()}
        if path or None in found.values():
            raise SystemExit(f"--method {label}: not a method of {rows}")
        results[label] = found
    return results


def _scored(methods: list[tuple[str, str, str]], data: Path, cache: Path, workers: int
            ) -> dict[str, dict[Condition, MethodResult]]:
    """Each of ``methods`` (LABEL=CHECKPOINT) scored on ``data``, or read from ``cache``."""
    bare = next((label for label, path, _ in methods if not path), None)
    if bare is not None:
        raise SystemExit(f"--method {bare}: give LABEL=CHECKPOINT[:auto] (bare: with --rows)")
    cache.mkdir(parents=True, exist_ok=True)
    results, todo = {}, []
    for label, path, rerank in methods:
        cached = cache / f"{_key(label, path, rerank, data)}.npz"
        if cached.exists():  # the bench's own rows format (no pickles)
            results[label] = {c: rs[0] for c, rs in load_recall(cached).items()}
        else:
            todo.append((label, path, rerank, cached))
    with ProcessPoolExecutor(max(1, min(workers, len(todo) or 1)),
                             mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(_score, label, path, rerank, data): (label, cached)
                   for label, path, rerank, cached in todo}
        for future, (label, cached) in futures.items():
            results[label] = future.result()
            save_rows(cached, {c: [r] for c, r in results[label].items()}, [])
            print(f"scored {label}", flush=True)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path)
    parser.add_argument("--rows", type=Path, help="a full run's rows.npz: its methods by name")
    parser.add_argument("--method", action="append", required=True, type=_parse_method)
    parser.add_argument("--pair", action="append", default=[])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cache", type=Path, default=Path("runs/seeds-cache"))
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    labels = [m[0] for m in args.method]
    pairs = [tuple(p.split(":")) for p in args.pair]
    for pair in pairs:
        if len(pair) != 2 or not set(pair) <= set(labels):
            raise SystemExit(f"--pair {':'.join(pair)}: give A:B, two --method labels")
    if args.rows is not None:
        results = _from_rows(args.rows, args.method)
    elif args.data is None:
        raise SystemExit("give --data SPLIT (methods to score) or --rows RUN/rows.npz")
    else:
        results = _scored(args.method, args.data, args.cache, args.workers)
    report: dict = {"data": str(args.rows or args.data), "methods": {}, "pairs": {}}
    conditions = list(next(iter(results.values())))
    for label, path, rerank in args.method:
        report["methods"][label] = {"checkpoint": path, "rerank": rerank, **{
            c.value: {k: _percent(v) for k, v in _figures(results[label][c]).items()}
            for c in conditions}}
    for a, b in pairs:
        report["pairs"][f"{a} - {b}"] = {
            c.value: {k: _percent(v) for k, v in _figures(results[a][c], results[b][c]).items()}
            for c in conditions}
    for c in conditions:
        print(f"\n## {c.value}: mean recall-tolerance and e = 0, % [95%]")
        for label in labels:
            row = report["methods"][label][c.value]
            print(f"| {label} | {_text(row['mean'])} | {_text(row['e0'])} |")
        for name, row in report["pairs"].items():
            print(f"| {name} | {_text(row[c.value]['mean'], '+')} | "
                  f"{_text(row[c.value]['e0'], '+')} |")
    if args.out is not None:
        args.out.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
