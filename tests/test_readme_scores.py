"""Every number in the README's "What it scores" is the one in docs/results.json,
docs/precision_recall.json or docs/rerank.json (the runs the section quotes), at the README's
rounding.

Each claim below is a pattern over the section (``.`` spans lines) and the numbers its groups
must hold; what is
left of the section once every claim's text is taken out must hold no digit, so a number
added to the section without a claim here fails too.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = json.loads((ROOT / "docs" / "results.json").read_text())
PRECISION_RECALL = json.loads((ROOT / "docs" / "precision_recall.json").read_text())
RERANK = json.loads((ROOT / "docs" / "rerank.json").read_text())  # the two-stage run
RERANK_TABLE = ("ocnn-clcr-rerank", "ocnn-clcr", "netvlad-rerank", "netvlad", "pixels")
TABLE = ("ocnn-clcr", "netvlad", "disloc", "pixels", "posenet")  # the table's columns
NUMBER = r"[-+]?\d[\d,]*(?:\.\d+)?"


def section() -> str:
    text = (ROOT / "README.md").read_text()
    return text.split("## What it scores", 1)[1].split("\n## ", 1)[0]


def numbers(text: str) -> list[float]:
    return [float(n.replace(",", "")) for n in re.findall(NUMBER, text)]


def recall(name: str, condition: str = "recall") -> dict:
    return next(r for r in RESULTS[condition] if r["name"] == name)


def points(interval: dict) -> list[float]:
    """A share's estimate and interval, in percent."""
    return [100 * interval[k] for k in ("estimate", "low", "high")]


def ocnn_minus(versus: dict) -> list[float]:
    """`versus_reference` is the other minus O-CNN; the README says O-CNN minus the other."""
    return [-100 * versus[k] for k in ("estimate", "high", "low")]


def mean_ci(name: str, condition: str = "recall") -> list[float]:
    return points(recall(name, condition)["intervals"]["mean_recall_tolerance"])


def exact_ci(name: str, condition: str = "recall") -> list[float]:
    return points(recall(name, condition)["intervals"]["recall_tolerance"][0])


def reranked(name: str, condition: str) -> dict:
    return next(r for r in RERANK["methods"] if r["name"] == name and r["condition"] == condition)


def reranked_ci(name: str, condition: str, key: str) -> list[float]:
    intervals = reranked(name, condition)["intervals"]
    return points(intervals["mean_recall_tolerance"] if key == "mean"
                  else intervals["recall_tolerance"][0])


def two_stage_lead(other: str, key: str) -> list[float]:
    """The two-stage O-CNN (the run's reference) minus ``other``, as mapped then rearranged."""
    out = []
    for condition in ("as-mapped", "rearranged"):
        versus = reranked(other, condition)["versus_reference"]
        out += ocnn_minus(versus["mean_recall_tolerance"] if key == "mean"
                          else versus["recall_tolerance"][0])
    return out


def pr(name: str) -> dict:
    return next(m for m in PRECISION_RECALL["methods"] if m["name"] == name)


def versus(entry: dict, key: str, sign: float = 1.0) -> list[float]:
    v = entry[key]
    low, high = (v["low"], v["high"]) if sign > 0 else (v["high"], v["low"])
    return [sign * 100 * v["difference"], sign * 100 * low, sign * 100 * high]


def mean_lead(other: str) -> list[float]:
    return [*ocnn_minus(recall(other)["versus_reference"]["mean_recall_tolerance"]),
            *ocnn_minus(recall(other, "recall_rearranged")["versus_reference"][
                "mean_recall_tolerance"])]


def exact_lead(other: str, condition: str) -> list[float]:
    return ocnn_minus(recall(other, condition)["versus_reference"]["recall_tolerance"][0])


def navigation(name: str) -> dict:
    return next(n for n in RESULTS["navigation"] if n["name"] == name)


OCNN = recall("ocnn-clcr")
SPLIT = RESULTS["settings"]["split"]
# A model's distance curve carries its shipped rule's operating point (``rule``); its rule's
# confidence is a curve of its own, swept like the others.
OCNN_DISTANCE, NETVLAD_DISTANCE = pr("ocnn-clcr"), pr("netvlad")
OCNN_CONFIDENCE, NETVLAD_CONFIDENCE = pr("ocnn-clcr rule"), pr("netvlad rule")
SCENES = navigation("ocnn-clcr")["episodes"] / RESULTS["settings"]["episodes_per_scene"]
SEQUENCE = json.loads((ROOT / "docs" / "sequence.json").read_text())
CONDITIONS = ("as-mapped", "rearranged")


def streams(kind: str, key: str) -> list[float]:
    """O-CNN's filtered minus per-frame answers (``kind``: with odometry or without), as
    mapped then rearranged, in points."""
    kinds = [SEQUENCE["methods"]["ocnn-clcr"]["conditions"][c]["kinds"][kind] for c in CONDITIONS]
    return [x for k in kinds for x in points(k["minus_per_frame"][key])]


def recovery(key: str) -> float:
    return SEQUENCE["methods"]["ocnn-clcr"]["conditions"]["as-mapped"]["kinds"]["filtered"][
        "recovery_frames"][key]

# (pattern, the numbers of its groups, in order)
CLAIMS: list[tuple[str, list[float]]] = [
    (r"`ocnn bench --metric all`, (\d+) minutes on (\d) CPU\s+cores",
     [float(re.search(r"It took (\d+) minutes", (ROOT / "docs" / "RESULTS.md").read_text())[1]),
      2.0]),  # the run's wall time is RESULTS.md's, on the 2-core machine it describes
    (r"an exemplar every (\S+) m, (\S+) queries in (\d+) rooms of (\d) unseen scenes",
     [SPLIT["spacing"], OCNN["queries"], OCNN["queries"] / SPLIT["queries_per_room"], SCENES]),
    (r"(\d+)% intervals, differences paired", [100 * OCNN["intervals"]["confidence"]]),
    (r"\| mean recall-tolerance, as mapped \(%\) \|([^\n]*)\|\n",
     [x for name in TABLE for x in mean_ci(name)]),
    (r"\| the same, furniture rearranged \(%\) \|([^\n]*)\|\n",
     [x for name in TABLE for x in mean_ci(name, "recall_rearranged")]),
    (r"\| recall at e = (0), as mapped \(%\) \|([^\n]*)\|\n",
     [OCNN["tolerances_m"][0], *[x for name in TABLE for x in exact_ci(name)]]),
    (r'\| "not in the map", the shipped rule: recall \(%\) at its precision \(%\) \|([^\n]*)\|\n',
     [100 * OCNN_DISTANCE["rule"]["recall"], 100 * OCNN_DISTANCE["rule"]["precision"],
      100 * NETVLAD_DISTANCE["rule"]["recall"], 100 * NETVLAD_DISTANCE["rule"]["precision"]]),
    (r"paired (\d+)% interval\s+\(as mapped / rearranged\); a method is called ahead only where "
     r"the\s+interval excludes (0)", [100 * OCNN["intervals"]["confidence"], 0.0]),
    *[(rf"At the mean, O-CNN is ahead of {label} by ({NUMBER}) points as mapped \(paired "
       rf"(\d+)% interval ({NUMBER}) to ({NUMBER})\) and\s+({NUMBER})\s+rearranged "
       rf"\(({NUMBER}) to ({NUMBER})\)",
       (lambda lead: [lead[0], 100 * OCNN["intervals"]["confidence"], *lead[1:]])(
           mean_lead(name)))
      for label, name in (("NetVLAD", "netvlad"), ("DisLoc", "disloc"), ("pixels", "pixels"),
                          ("PoseNet", "posenet"))],
    (r"At e = (0) \(the exact exemplar, (\S+) m from its neighbours\) O-CNN is not ahead: "
     r"pixels is\s+ahead of it, (.*?); NetVLAD and O-CNN are not told apart\s+across seeds: "
     r"this run's (.*?)\s+does not hold for all three retrained seed pairs",
     [0.0, SPLIT["spacing"], *exact_lead("pixels", "recall"),
      *exact_lead("pixels", "recall_rearranged"), *exact_lead("netvlad", "recall"),
      *exact_lead("netvlad", "recall_rearranged")]),
    (r"At e = (0), O-CNN is ahead of DisLoc by (.*?)\.\n",
     [0.0, *exact_lead("disloc", "recall"), *exact_lead("disloc", "recall_rearranged")]),
    (r"Navigation \((\d+) paired episodes\): O-CNN (.*?), NetVLAD (.*?); not told\s+apart, "
     r"(.*?)\.\n",
     [navigation("ocnn-clcr")["episodes"], *points(navigation("ocnn-clcr")["success_interval"]),
      *points(navigation("netvlad")["success_interval"]),
      *ocnn_minus(navigation("netvlad")["versus_reference"]["success_rate"])]),
    (r"Sweeping a threshold on these evaluation queries instead, for\s+(\d+)% precision",
     [99.0]),
    (r"O-CNN's rule\s+then recalls (\S+)%, NetVLAD's (\S+)%, DisLoc (\S+)% and pixels (\S+)%",
     [100 * OCNN_CONFIDENCE["recall_at"]["99"], 100 * NETVLAD_CONFIDENCE["recall_at"]["99"],
      100 * pr("disloc")["recall_at"]["99"], 100 * pr("pixels")["recall_at"]["99"]]),
    (r"NetVLAD's rule (.*?); NetVLAD's distance (.*?);\s+pixels (.*?); DisLoc (.*?); "
     r"O-CNN's own distance threshold (.*?)\.\n",
     [*versus(NETVLAD_CONFIDENCE, "versus_main"), *versus(NETVLAD_DISTANCE, "versus_main"),
      *versus(pr("pixels"), "versus_main"), *versus(pr("disloc"), "versus_main"),
      *versus(OCNN_CONFIDENCE, "versus_score", -1.0)]),
    (r"Streams \(`ocnn bench --metric sequence`, (\d+) walks at (\d) Hz in (\d) scenes, with "
     r"noisy\s+odometry\): O-CNN's filtered answers minus its per-frame ones, as mapped / "
     r"rearranged, at the\s+mean (.*?) and at e = (0) (.*?) \(ahead\); recall at (\d+)% "
     r"precision (.*?) \(not told\s+apart\); without odometry at the mean (.*?) \(behind as\s+"
     r"mapped, not told apart rearranged\)\. After a kidnap the filter is right again within "
     r"(\d+)\s+frames \(median; (\d+)th percentile (\d+) / (\d+)\)\.",
     [SEQUENCE["methods"]["ocnn-clcr"]["conditions"]["as-mapped"]["walks"], 5.0,
      len(SEQUENCE["evaluation_scenes"]), *streams("filtered", "mean"), 0.0,
      *streams("filtered", "e0"), 99.0, *streams("filtered", "recall_at_99"),
      *streams("filtered, no odometry", "mean"), recovery("median"), 90.0, recovery("p90"),
      SEQUENCE["methods"]["ocnn-clcr"]["conditions"]["rearranged"]["kinds"]["filtered"][
          "recovery_frames"]["p90"]]),
    (r"O-CNN finds a place within (\S+) m for (\S+)% of queries, the relative rotation within "
     r"(\d+)\s+degrees for (\S+)% of those within (\d) m, and the distance in metres within "
     r"(\S+) m for (\S+)% of\s+those within (\d) m",
     [OCNN["tolerances_m"][5], 100 * OCNN["recall_tolerance"][5], 18.0,
      100 * OCNN["rotation_within_18deg"], 1.0, 0.5, 100 * OCNN["metres_within_0.5m"], 2.0]),
    (r"Two stages \(issue (22)\): the same run's two-stage rows,\s+(\S+) queries a condition",
     [22.0, RERANK["methods"][0]["queries"]]),
    *[(rf"\| {label} \|([^\n]*)\|\n",
       [x for name in RERANK_TABLE for x in reranked_ci(name, condition, key)])
      for label, condition, key in (
          (r"recall at e = 0, two-stage run, as mapped \(%\)", "as-mapped", "exact"),
          (r"recall at e = 0, two-stage run, rearranged \(%\)", "rearranged", "exact"),
          (r"mean recall-tolerance, two-stage run, as mapped \(%\)", "as-mapped", "mean"),
          (r"mean recall-tolerance, two-stage run, rearranged \(%\)", "rearranged", "mean"))],
    *[(rf"{label}: (.*?) at e = 0 and (.*?) at the mean\.\n",
       [*two_stage_lead(name, "exact"), *two_stage_lead(name, "mean")])
      for label, name in (("minus its single stage", "ocnn-clcr"),
                          ("minus NetVLAD's two stages", "netvlad-rerank"),
                          ("minus pixels", "pixels"))],
]


@pytest.mark.parametrize("pattern, expected", CLAIMS, ids=[str(i) for i in range(len(CLAIMS))])
def test_each_claim_holds_the_runs_numbers(pattern, expected):
    match = re.search(pattern, section(), re.S)
    assert match, f"README 'What it scores' no longer says: {pattern}"
    found = [x for group in match.groups() for x in numbers(group)]
    digits = [len(n.split(".")[1]) if "." in n else 0
              for group in match.groups() for n in re.findall(NUMBER, group)]
    assert len(found) == len(expected), (match.group(0), found, expected)
    for value, want, places in zip(found, expected, digits):
        assert value == pytest.approx(round(want, places), abs=1e-9), (match.group(0), found,
                                                                        expected)


def test_every_number_of_the_section_is_a_claims():
    left = section()
    for pattern, _ in CLAIMS:
        left = re.sub(pattern, "", left, count=1, flags=re.S)
    assert not re.findall(r"\d", left), re.findall(rf".{{0,40}}{NUMBER}.{{0,20}}", left)


def test_the_seed_claims_hold_for_the_three_same_seed_pairs():
    """README: O-CNN ahead of NetVLAD at the mean in every same-seed pair; NetVLAD not ahead
    at e = 0 in all three, in either condition (docs/seeds.json, the retrained checkpoints)."""
    seeds = json.loads((ROOT / "docs" / "seeds.json").read_text())
    pairs = [seeds["pairs"][f"ocnn-s{s} - netvlad-s{s}"] for s in range(3)]
    text = (ROOT / "README.md").read_text()
    assert "retrained with three seeds, it is ahead in every same-seed pair" in text
    assert all(p[c]["mean"]["low"] > 0 for p in pairs for c in ("as-mapped", "rearranged"))
    assert "does not hold for all three retrained seed pairs" in text
    assert all(not all(p[c]["e0"]["high"] < 0 for p in pairs) for c in ("as-mapped", "rearranged"))

