"""The house's import rules (DESIGN.md, README "Layout"), checked from the source.

- the product (`ocnn_cli/*.py` and the product's commands) never imports the lab
  (`ocnn_cli.lab`: world, bench, navigation and the training glue);
- `models/` and `db/` never import the rest of `ocnn_cli`; `db/` never imports `models/`;
- `world/` imports no other part of `ocnn_cli`;
- nothing imports a top-level `models` or `db`: they install as `ocnn_cli.models` and
  `ocnn_cli.db`, so a user's own `models.py` beside a script cannot shadow them.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PRODUCT_COMMANDS = ("common", "export", "map", "query", "serve")


def imported_modules(path: Path) -> set[str]:
    """Every module ``path`` imports, at any depth (function-level imports included)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def sources(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*.py") if "__pycache__" not in p.parts)


def product_files() -> list[Path]:
    top = sorted((ROOT / "ocnn_cli").glob("*.py")) + sources(ROOT / "ocnn_cli" / "sfm")
    commands = [ROOT / "ocnn_cli" / "commands" / f"{name}.py" for name in PRODUCT_COMMANDS]
    return [p for p in top if p.name != "cli.py"] + commands


def offenders(files: list[Path], forbidden: tuple[str, ...],
              allowed: tuple[str, ...] = ()) -> list[str]:
    found = []
    for path in files:
        for module in sorted(imported_modules(path)):
            hit = any(module == f or module.startswith(f + ".") for f in forbidden)
            ok = any(module == a or module.startswith(a + ".") for a in allowed)
            if hit and not ok:
                shown = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
                found.append(f"{shown} imports {module}")
    return found


def test_the_product_never_imports_the_lab() -> None:
    assert product_files(), "no product files found"
    assert offenders(product_files(), ("ocnn_cli.lab",)) == []


def test_models_and_db_never_import_the_rest_of_ocnn_cli() -> None:
    assert offenders(sources(ROOT / "models"), ("ocnn_cli",),
                     ("ocnn_cli.models", "ocnn_cli.db")) == []
    assert offenders(sources(ROOT / "db"), ("ocnn_cli",), ("ocnn_cli.db",)) == []


def test_the_world_imports_no_other_part_of_ocnn_cli() -> None:
    world = ROOT / "ocnn_cli" / "lab" / "world"
    assert sources(world)
    assert offenders(sources(world), ("ocnn_cli",), ("ocnn_cli.lab.world",)) == []


def test_nothing_imports_a_shadowable_top_level_package() -> None:
    files = [p for folder in ("ocnn_cli", "models", "db", "tests", "benchmarks")
             for p in sources(ROOT / folder)]
    assert offenders(files, ("models", "db")) == []


def test_the_rules_catch_a_breach(tmp_path: Path) -> None:
    """The checker itself: a lab import inside a function is found."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from ocnn_cli.lab.world import scenes\n")
    assert offenders([bad], ("ocnn_cli.lab",)) != []


def test_a_users_models_py_does_not_shadow_the_package(tmp_path: Path, pano_dir: Path) -> None:
    """A script beside its own models.py and db.py builds and queries a map through the API."""
    for shadow in ("models.py", "db.py"):
        (tmp_path / shadow).write_text(f"raise ImportError('the user\'s {shadow} was imported')\n")
    script = tmp_path / "robot.py"
    script.write_text(textwrap.dedent(f"""
        from ocnn_cli import Localizer, Pose
        with Localizer.open({str(tmp_path / "map")!r}, "pixels", create=True) as loc:
            loc.add({str(pano_dir / "p3.png")!r}, "door", Pose(name="door", x=1.0, y=2.5))
            print(loc.query({str(pano_dir / "p3.png")!r}).best.name)
    """))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "door"
