"""Issue 24's measurements back to back, torch against ONNX Runtime, in one compact table.

    .venv/bin/python benchmarks/issue24.py [--split ocnn-data/SPLIT] [--logs DIR]

Runs, one after the other on the same maps and JPEGs: benchmarks/runtime.py (the network
alone, one thread), benchmarks/query.py (map build and warm `Localizer.query` by stage, on
the split's home-11, the default second stage), benchmarks/serve.py (`ocnn serve` with 1, 2
and 4 clients, 1 and then 2 workers; the in-process query; cold `ocnn query img.jpg` and
`ocnn --help`), the two backends side by side inside each (interleaved run by run, query by
query or round by round). Prints the load average at the start and
the end, and the figures the issue's targets name with the ratio of the two backends; every
script's full output is kept in ``--logs``. About 7 minutes on an idle 2-core machine.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SPLIT = Path("ocnn-data/test-128x256-seed0-s0.1-l4-r500-d3-nfov256-rearranged")
BACKENDS = ("onnx", "torch")
QUERY_STAGES = ("decode", "network", "search", "rerank", "total")


def run(script: str, args: list[str], logs: Path) -> str:
    """A benchmark's stdout (kept in ``logs``); its progress goes to this terminal."""
    print(f"running {script} {' '.join(args)}", flush=True)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, str(HERE / script), *args], stdout=subprocess.PIPE,
                          text=True, check=True, env={**os.environ, "PYTHONPATH": str(HERE.parent)})
    (logs / f"{Path(script).stem}.txt").write_text(done.stdout)
    print(f"  {time.perf_counter() - start:.0f} s", flush=True)
    return done.stdout


def _number(pattern: str, text: str) -> float:
    found = re.search(pattern, text, re.MULTILINE)
    if found is None:
        raise SystemExit(f"no figure matching {pattern!r} in a benchmark's output")
    return float(found.group(1))


def runtime_rows(out: str) -> list[tuple[str, float, float, str]]:
    """(measure, onnx, torch, unit) rows from benchmarks/runtime.py."""
    onnx = _number(r"^\| onnxruntime, static batch 1 \(shipped\) \| 1 \| ([\d.]+)", out)
    torch = _number(r"^\| torch eager \| 1 \| ([\d.]+)", out)
    imports = (_number(r"^\| onnxruntime \| ([\d.]+)", out), _number(r"^\| torch \| ([\d.]+)", out))
    return [("network a panorama, median, 1 thread", onnx, torch, "ms"),
            ("import the runtime (fresh process)", *imports, "s")]


def query_rows(out: str) -> list[tuple[str, float, float, str]]:
    """Rows from benchmarks/query.py (its blocks come in BACKENDS order)."""
    blocks = out.split("\nmodel ")[1:]
    per = [{"build": _number(r"= ([\d.]+) panoramas/s", b),
            **{stage: _number(rf"^  {stage}\s+([\d.]+) ms", b)
               for stage in QUERY_STAGES}} for b in blocks]
    rows = [("map build, panoramas/s", per[0]["build"], per[1]["build"], "/s")]
    rows += [(f"Localizer.query (.png), {stage}, p50", per[0][stage], per[1][stage], "ms")
             for stage in QUERY_STAGES]
    return rows


def serve_rows(out: str) -> list[tuple[str, float, float, str]]:
    """Rows from benchmarks/serve.py's table (columns in BACKENDS order)."""
    rows = []
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) != 3 or not re.match(r"[+-]?\d", cells[1]):
            continue
        name, values = cells[0], cells[1:]
        numbers = [float(re.match(r"[+-]?[\d.]+", v).group()) for v in values]
        unit = re.search(r"[a-z][a-z/]*", values[0]).group()
        rows.append((name.replace("`", "").replace(" (server CPU a query)", ""), *numbers,
                     unit))
        cpu = [re.search(r"\(([\d.]+) ms\)", v) for v in values]
        if all(cpu):
            rows.append(("  server CPU a query there", *(float(c.group(1)) for c in cpu), "ms"))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", type=Path, default=SPLIT,
                        help="the dense evaluation split (its home-11 is queried)")
    parser.add_argument("--logs", type=Path, help="keep every script's output here")
    parser.add_argument("--queries", type=int, default=200,
                        help="serve.py's queries a latency figure (half that a client and round)")
    parser.add_argument("--rounds", type=int, default=6, help="serve.py's rounds a server figure")
    args = parser.parse_args()
    if not (args.split / ".complete").exists():
        raise SystemExit(f"{args.split}: not a complete rendered split")
    start_load = os.getloadavg()
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ocnn-issue24-") as tmp:
        logs = args.logs or Path(tmp)
        logs.mkdir(parents=True, exist_ok=True)
        one_scene = Path(tmp) / "split"
        one_scene.mkdir()
        (one_scene / "home-11").symlink_to((args.split / "home-11").resolve())
        rows = runtime_rows(run("runtime.py", ["--repeats", "10"], logs))
        rows += query_rows(run("query.py", ["--data", str(one_scene), "--queries", "100",
                                            "--backends", *BACKENDS, "--rerank", "auto"], logs))
        served = run("serve.py", ["--queries", str(args.queries), "--rounds", str(args.rounds),
                                  "--workers", "1", "2", "--backends", *BACKENDS], logs)
        rows += serve_rows(served)
    end_load = os.getloadavg()
    print(f"\nload average (1, 5, 15 min) at the start {start_load[0]:.1f} {start_load[1]:.1f} "
          f"{start_load[2]:.1f}, at the end {end_load[0]:.1f} {end_load[1]:.1f} "
          f"{end_load[2]:.1f}; {os.cpu_count()} CPUs; {time.perf_counter() - started:.0f} s")
    width = max(len(r[0]) for r in rows)
    print(f"\n{'measure':<{width}}  {'onnx':>9}  {'torch':>9}  onnx speed-up (unit)")
    for name, onnx, torch, unit in rows:
        rate = unit.endswith("/s")  # higher is better; a time, lower is
        ratio = (onnx / torch if rate else torch / onnx) if onnx > 0 and torch > 0 else None
        shown = "" if ratio is None else f"{ratio:.2f}x"
        print(f"{name:<{width}}  {onnx:9.2f}  {torch:9.2f}  {shown:>8} ({unit})")
    print("\nonnx's speed-up, paired (benchmarks/serve.py: queries asked in turn, rounds):")
    for line in served.splitlines():
        if line.startswith("speed-up |"):
            _, name, speedup = (cell.strip() for cell in line.split("|"))
            print(f"  {name}: {speedup}")


if __name__ == "__main__":
    main()
