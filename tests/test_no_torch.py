"""The query path never imports torch: the map commands, `ocnn query`, the service and the
`Localizer` run the exported networks in ONNX Runtime, and cards load without torch."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from conftest import photo_panorama, write_rgb

SCRIPT = textwrap.dedent("""
    import sys
    from pathlib import Path

    from typer.testing import CliRunner

    from ocnn_cli import Localizer
    from ocnn_cli.cli import app

    panos, map_path, extra = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
    runner = CliRunner()
    for args in (["map", "build", str(panos)], ["map", "info"], ["map", "list"],
                 ["map", "verify"], ["query", str(panos / "p2.png"), "--json"],
                 ["map", "remove", "p1.png"]):
        done = runner.invoke(app, [*args, "--map", map_path])
        assert done.exit_code == 0, (args, done.output)
    with Localizer.open(map_path) as loc:
        assert loc.query(panos / "p3.png").best.name == "p3.png"
        assert loc.add(extra, "extra")
        assert loc.query(extra).best.name == "extra"

    from fastapi.testclient import TestClient

    from ocnn_cli.service import create_app

    with Localizer.open(map_path) as loc, TestClient(create_app(loc)) as client:
        reply = client.post("/v1/query", content=(panos / "p4.png").read_bytes(),
                            headers={"Content-Type": "image/png"})
        assert reply.status_code == 200 and reply.json()["exemplar"] == "p4.png", reply.text
    print(sorted(m for m in sys.modules if m.split(".")[0] == "torch"))
""")


def test_map_query_add_and_serve_never_import_torch(tmp_path):
    panos = tmp_path / "panos"
    panos.mkdir()
    for i in range(6):
        write_rgb(panos / f"p{i}.png", photo_panorama(i, (160, 320)))
    extra = write_rgb(tmp_path / "extra.png", photo_panorama(11, (160, 320)))
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(panos), str(tmp_path / "map"),
                           str(extra)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines()[-1] == "[]"
