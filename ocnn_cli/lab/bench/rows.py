"""The per-query rows every interval of a `--metric all` run is computed from, kept beside its
results.json as ``rows.npz`` (compressed numpy arrays, no pickles), so that each figure and
interval can be recomputed without rerunning the bench.

- ``recall/<condition>/<method>/<field>``: one entry a query, in the split's order (the
  fields of `MethodResult`); `load_recall` rebuilds the results, whose ``intervals()`` and
  ``difference_to()`` are results.json's. A query's own fields (its scene, name, true place
  and distance to it) are the same for every method; where they are, they are kept once, as
  ``recall/<condition>/<field>`` (a full run's rows are a third of the size so).
- ``open_set/<curve's method>/<field>``: one entry a (trial, query) row of the "not in the
  map" run (the fields of `OpenSetScores`); `load_open_set` rebuilds them, from which
  `precision_recall.pr_curve` and `paired_bootstrap` give precision_recall.json's curves and
  intervals. The navigation episodes are in results.json itself (``per_episode``).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ocnn_cli.lab.bench.recall import Condition, MethodResult

if TYPE_CHECKING:
    from ocnn_cli.lab.bench.precision_recall import OpenSetScores

ROWS_FILE = "rows.npz"
RECALL_FIELDS = ("scene", "query", "predicted", "truth", "error_m", "distance_m",
                 "rotation_ok", "metres_ok", "seconds")
TEXT_FIELDS = ("scene", "query", "predicted", "truth")  # names, kept as strings
QUERY_FIELDS = ("scene", "query", "truth", "distance_m")  # the query's, not the method's
OPEN_SET_FIELDS = ("score", "correct", "in_map", "query", "scene", "trial", "own",
                   "confidence", "accepted")


def save_rows(path: Path, recall: dict[Condition, list[MethodResult]],
              open_set: list[OpenSetScores]) -> Path:
    """Write every row of ``recall`` (by condition) and ``open_set`` to ``path`` (.npz)."""
    arrays: dict[str, np.ndarray] = {}

    def put(key: str, name: str, value) -> None:
        arrays[f"{key}/{name}"] = np.asarray(value, dtype=str if name in TEXT_FIELDS else None)

    for condition, results in recall.items():
        prefix = f"recall/{Condition(condition).value}"
        shared = [name for name in QUERY_FIELDS if results and all(
            np.array_equal(getattr(r, name), getattr(results[0], name)) for r in results)]
        for name in shared:
            put(prefix, name, getattr(results[0], name))
        for result in results:
            for name in RECALL_FIELDS:
                value = getattr(result, name)
                if value is not None and name not in shared:
                    put(f"{prefix}/{result.name}", name, value)
    for scores in open_set:
        arrays[f"open_set/{scores.name}/score_name"] = np.asarray(scores.score_name)
        for name in OPEN_SET_FIELDS:
            value = getattr(scores, name)
            if value is not None:
                arrays[f"open_set/{scores.name}/{name}"] = np.asarray(value)
    np.savez_compressed(path, **arrays)
    return path


def _grouped(rows: np.lib.npyio.NpzFile, prefix: str) -> dict[tuple[str, ...], dict]:
    """``prefix/.../field`` keys as {(the parts between): {field: array}}, in file order."""
    groups: dict[tuple[str, ...], dict] = {}
    for key in rows.files:
        parts = key.split("/")
        if parts[0] == prefix:
            groups.setdefault(tuple(parts[1:-1]), {})[parts[-1]] = rows[key]
    return groups


def load_recall(path: Path) -> dict[Condition, list[MethodResult]]:
    """The recall results of every condition and method, as `save_rows` wrote them."""
    with np.load(path, allow_pickle=False) as rows:
        groups = _grouped(rows, "recall")
    shared = {parts[0]: fields for parts, fields in groups.items() if len(parts) == 1}
    recall: dict[Condition, list[MethodResult]] = {}
    for parts, own in groups.items():
        if len(parts) == 1:
            continue
        condition, name = parts
        fields = {**shared.get(condition, {}), **own}
        recall.setdefault(Condition(condition), []).append(MethodResult(
            name=name, scene=fields["scene"].astype(object),
            query=fields["query"].tolist(), predicted=fields["predicted"].tolist(),
            truth=fields["truth"].tolist(), error_m=fields["error_m"],
            distance_m=fields["distance_m"], rotation_ok=fields.get("rotation_ok"),
            metres_ok=fields.get("metres_ok"), seconds=fields["seconds"],
            condition=Condition(condition)))
    return recall


def load_open_set(path: Path) -> list[OpenSetScores]:
    """The "not in the map" rows of every scored method, as `save_rows` wrote them."""
    from ocnn_cli.lab.bench.precision_recall import OpenSetScores

    with np.load(path, allow_pickle=False) as rows:
        groups = _grouped(rows, "open_set")
    return [OpenSetScores(name=name, score_name=str(fields.pop("score_name")), **fields)
            for (name,), fields in groups.items()]
