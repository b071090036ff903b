"""`ocnn serve`: a real server process on an ephemeral loopback port, a real HTTP client."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import zlib
from contextlib import contextmanager
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from conftest import photo_map, photo_panorama, write_rgb
from ocnn_cli.db.store import MapStore

from ocnn_cli.descriptors import load_embedder
from ocnn_cli.mapping import build_map

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def _ocnn(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ocnn_cli", *args], capture_output=True,
                          text=True, env=_env(), timeout=300, **kwargs)


@contextmanager
def running_server(map_path: Path, *extra: str, log: bool = False):
    """`ocnn serve` on 127.0.0.1 and a free port; yields (base URL, process); stops it.
    Quiet unless ``log``: nothing reads the pipe of its request log before it stops."""
    port = _free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "ocnn_cli", "serve", "--map", str(map_path), "--port", str(port),
         *extra, *([] if log else ["--quiet"])], env=_env(), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            assert process.poll() is None, process.stdout.read()
            try:
                if httpx.get(f"{url}/healthz", timeout=2, headers=_auth(extra)).status_code \
                        in (200, 401):
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "server did not start"
            time.sleep(0.2)
        yield url, process
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def _auth(extra: tuple[str, ...]) -> dict[str, str]:
    if "--token-file" not in extra:
        return {}
    token = Path(extra[extra.index("--token-file") + 1]).read_text().strip()
    return {"Authorization": f"Bearer {token}"}


def _post_image(url: str, path_or_bytes, **params) -> httpx.Response:
    data = path_or_bytes if isinstance(path_or_bytes, bytes) else Path(path_or_bytes).read_bytes()
    kind = "image/png" if data.startswith(b"\x89PNG") else "image/jpeg"
    return httpx.post(f"{url}/v1/query", params=params, content=data,
                      headers={"Content-Type": kind}, timeout=60)


def _add(url: str, data: bytes, **params) -> httpx.Response:
    return httpx.post(f"{url}/v1/exemplars", params=params, content=data,
                      headers={"Content-Type": "image/png"}, timeout=60)


@pytest.fixture(scope="module")
def served(tmp_path_factory, tiny_checkpoint):
    """A server over an 8-exemplar map built with the tiny O-CNN (the CLI's query path)."""
    root = tmp_path_factory.mktemp("served")
    map_path = photo_map(root, str(tiny_checkpoint))
    panos = root / "panos"
    with running_server(map_path, "--max-body-mb", "1") as (url, _):
        yield url, map_path, panos


def test_query_equals_cli_json(served):
    url, map_path, panos = served
    cli = _ocnn("query", str(panos / "p3.png"), "--map", str(map_path), "--json", "--top-k", "3")
    assert cli.returncode == 0, cli.stderr
    expected = json.loads(cli.stdout)
    response = _post_image(url, panos / "p3.png", top_k=3, name=str(panos / "p3.png"))
    assert response.status_code == 200, response.text
    assert response.json() == expected
    assert len(expected["top"]) == 3
    best = expected["top"][0]  # the best match, named and rounded as at the top level
    assert best == {key: expected[key] for key in best}
    assert all(m["feature_distance"] == round(m["feature_distance"], 6) for m in expected["top"])


def test_max_metres_decides_as_the_cli_does(served):
    url, map_path, panos = served
    for limit in ("0.5", "3.0"):
        cli = _ocnn("query", str(panos / "p5.png"), "--map", str(map_path), "--json",
                    "--max-metres", limit)
        assert cli.returncode == 0, cli.stderr
        expected = json.loads(cli.stdout)
        assert expected["in_map"] is (expected["metres"] <= float(limit))
        response = _post_image(url, panos / "p5.png", name=str(panos / "p5.png"),
                               max_metres=limit)
        assert response.status_code == 200, response.text
        assert response.json() == expected
    outside = _post_image(url, panos / "p5.png", max_metres=9)  # the calibration ends at 3 m
    assert outside.status_code == 422  # a bad parameter (docs/API.md), named as sent
    assert "max_metres 9: outside the calibration" in outside.json()["error"]


def test_batch_answers_each_image(served):
    url, _, panos = served
    files = [("images", (f"p{i}.png", (panos / f"p{i}.png").read_bytes(), "image/png"))
             for i in (1, 6)]
    response = httpx.post(f"{url}/v1/query/batch", params={"top_k": 1}, files=files, timeout=60)
    assert response.status_code == 200, response.text
    answers = response.json()["answers"]
    assert [a["query"] for a in answers] == ["p1.png", "p6.png"]
    for answer in answers:  # each as a single query of the same image answers
        alone = _post_image(url, panos / answer["query"], top_k=1, name=answer["query"])
        assert alone.json() == answer


def test_batch_answers_the_good_files_beside_a_bad_one(served):
    url, _, panos = served
    files = [("images", ("p1.png", (panos / "p1.png").read_bytes(), "image/png")),
             ("images", ("notes.png", b"not an image at all", "image/png")),
             ("images", ("p6.png", (panos / "p6.png").read_bytes(), "image/png"))]
    response = httpx.post(f"{url}/v1/query/batch", params={"top_k": 1}, files=files, timeout=60)
    assert response.status_code == 200, response.text
    first, bad, last = response.json()["answers"]
    assert bad == {"query": "notes.png", "error": "notes.png: not a JPEG or PNG image"}
    for answer in (first, last):
        alone = _post_image(url, panos / answer["query"], top_k=1, name=answer["query"])
        assert alone.json() == answer


def test_openapi_answer_schema_has_every_field_of_the_answer(served):
    url, _, panos = served
    schemas = httpx.get(f"{url}/openapi.json").json()["components"]["schemas"]
    answer = _post_image(url, panos / "p2.png", top_k=2).json()
    for model, body in (("AnswerModel", answer), ("MatchModel", answer["top"][0])):
        assert set(schemas[model]["properties"]) == set(body), model
        assert set(schemas[model]["required"]) == set(body), model


def test_add_then_query_finds_it_and_delete_removes_it(served):
    url, map_path, _ = served
    new = photo_panorama(13, (80, 160))[::-1].copy()  # upside down: unlike any exemplar
    ok, png = cv2.imencode(".png", new[..., ::-1])
    response = _add(url, png.tobytes(), name="kitchen door", x=4.5, y=2.0, room="kitchen")
    assert response.status_code == 201, response.text
    top = _post_image(url, png.tobytes(), top_k=9).json()["top"]  # the untrained net may tie
    found = [m for m in top if m["exemplar"] == "kitchen door"]
    assert found and found[0]["feature_distance"] < 1e-4 and found[0]["position"] == [4.5, 2.0]
    kept = [row["source"] for row in MapStore.open(map_path).list() if row["name"] ==
            "kitchen door"]
    assert kept[0].startswith("images/") and (map_path / kept[0]).read_bytes() == png.tobytes()
    again = _add(url, png.tobytes(), name="another name")  # the same image: already held
    assert again.status_code == 200  # and it says under which name the map holds it
    assert again.json() == {"name": "another name", "added": False, "held_as": "kitchen door"}
    taken = _add(url, cv2.imencode(".png", new[:, ::-1, ::-1])[1].tobytes(), name="kitchen door")
    assert taken.status_code == 409 and "already in the map" in taken.json()["error"]
    gone = httpx.delete(f"{url}/v1/exemplars/kitchen door", timeout=60)
    assert gone.status_code == 200 and gone.json()["removed"] == 1
    assert not (map_path / kept[0]).exists()  # the removal removes the image it kept
    top = _post_image(url, png.tobytes(), top_k=9).json()["top"]
    assert "kitchen door" not in [m["exemplar"] for m in top] and len(top) == 8
    assert httpx.get(f"{url}/v1/map").json()["exemplars"] == 8


def _huge_png(panos: Path) -> bytes:
    data = bytearray((panos / "p0.png").read_bytes())
    data[16:24] = (200_000).to_bytes(4, "big") + (100_000).to_bytes(4, "big")  # IHDR size
    data[29:33] = zlib.crc32(bytes(data[12:29])).to_bytes(4, "big")
    return bytes(data)


def test_bad_inputs_get_their_status_and_a_json_error(served):
    url, map_path, panos = served
    before = MapStore.open(map_path).info()["index_generation"]
    good = (panos / "p0.png").read_bytes()
    wide = cv2.imencode(".jpg", np.zeros((64, 200, 3), np.uint8))[1].tobytes()
    jpeg = cv2.imencode(".jpg", photo_panorama(1, (80, 160)))[1].tobytes()
    cases = [
        (_post_image(url, b"hello, not an image"), 422, "not a JPEG or PNG"),
        (_post_image(url, jpeg[: len(jpeg) // 2]), 422, "truncated"),
        (_post_image(url, wide), 422, "pass force=true to resize"),
        (_post_image(url, _huge_png(panos)), 422, "too large"),
        (httpx.post(f"{url}/v1/query", content=good, headers={"Content-Type": "text/plain"}),
         415, "Content-Type"),
        (_post_image(url, b"\xff\xd8" + os.urandom(2 * 1024 * 1024)), 413, "over the limit"),
        (_post_image(url, good, top_k="many"), 422, "top_k"),
        (_add(url, good, name="../../outside.png"), 400, "must not contain '/'"),
        (_add(url, good, name=".."), 400, "is reserved"),
        (_add(url, good, name="."), 400, "is reserved"),
        (httpx.post(f"{url}/v1/exemplars?name=caf%E9", content=good,
                    headers={"Content-Type": "image/png"}), 400, "not valid UTF-8"),
        (_add(url, good, name="p0 copy", x=1), 422, "both x and y"),
        (_add(url, wide, name="wide"), 422, "pass force=true to resize"),
        (httpx.delete(f"{url}/v1/exemplars/nothing-here"), 404, "not in the map"),
        (httpx.get(f"{url}/v1/nowhere"), 404, "Not Found"),
    ]
    for response, status, words in cases:
        assert response.status_code == status, (words, response.text)
        body = response.json()
        assert set(body) == {"error"} and words in body["error"], body
        assert "\n" not in body["error"] and "Traceback" not in body["error"]
    chunked = httpx.post(f"{url}/v1/query", headers={"Content-Type": "image/jpeg"},
                         content=iter([b"\xff\xd8" + b"\0" * 600_000] * 3))  # no length
    assert chunked.status_code == 413
    assert MapStore.open(map_path).info()["index_generation"] == before
    assert not list(map_path.rglob("outside.png")) and not (map_path.parent /
                                                            "outside.png").exists()


def test_adds_at_a_position_that_is_not_finite_are_bad_input_and_leave_no_file(served):
    url, map_path, _ = served
    png = cv2.imencode(".png", photo_panorama(14, (80, 160))[::-1])[1].tobytes()
    for position in ({"x": "nan", "y": "1"}, {"x": "1", "y": "inf"},
                     {"x": "0", "y": "0", "yaw_deg": "-inf"}):
        response = _add(url, png, name="n", **position)
        assert response.status_code == 422, response.text
        assert "not a finite number" in response.json()["error"]
    assert httpx.get(f"{url}/healthz").json()["exemplars"] == 8
    kept = map_path / "images"
    assert not kept.exists() or list(kept.iterdir()) == []
    assert _ocnn("map", "verify", "--map", str(map_path)).returncode == 0


def test_docs_page_loads_only_what_the_app_serves(tmp_path, pano_dir):
    """`/docs` offline: every script, style and icon of the page comes from the app."""
    from fastapi.testclient import TestClient

    from ocnn_cli.localize import Localizer
    from ocnn_cli.service import create_app

    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    with Localizer.open(map_path) as localizer, TestClient(create_app(localizer)) as client:
        page = client.get("/docs")
        assert page.status_code == 200
        urls = re.findall(r'(?:src|href)="([^"]+)"', page.text)
        urls += re.findall(r"url: '([^']+)'", page.text)
        assert len(urls) == 4 and all(u.startswith("/") for u in urls), urls
        assert "http" not in page.text.lower().replace("http-equiv", "")
        for url in urls:
            response = client.get(url)
            assert response.status_code == 200 and len(response.content) > 500, url
        script = next(u for u in urls if u.endswith(".js"))
        assert "SwaggerUIBundle" in client.get(script).text
        assert client.get("/docs/assets/..%2Fmap.db").status_code == 404
    with Localizer.open(map_path) as localizer, TestClient(create_app(localizer, "t0k")) as c:
        assert c.get(script).status_code == 401  # with a token, the docs' files need it too


@pytest.mark.slow
def test_a_map_rebuilt_with_another_model_is_served_with_that_model(tmp_path, pano_dir,
                                                                    tiny_checkpoint,
                                                                    other_tiny_checkpoint):
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder(str(tiny_checkpoint)))
    query = cv2.imencode(".png", photo_panorama(21, (80, 160))[::-1])[1].tobytes()
    (tmp_path / "q.png").write_bytes(query)
    with running_server(map_path) as (url, _):
        before = _post_image(url, query, name="q.png", top_k=3)
        assert before.status_code == 200, before.text
        rebuilt = _ocnn("map", "build", str(pano_dir), "--map", str(map_path), "--model",
                        str(other_tiny_checkpoint), "--rebuild", "-q")
        assert rebuilt.returncode == 0, rebuilt.stderr
        cli = _ocnn("query", str(tmp_path / "q.png"), "--map", str(map_path), "--json",
                    "--top-k", "3")
        assert cli.returncode == 0, cli.stderr
        after = _post_image(url, query, name="q.png", top_k=3)
        assert after.status_code == 200, after.text
        assert after.json() == json.loads(cli.stdout) != before.json()
        model = httpx.get(f"{url}/v1/map").json()["model_sha256"]
        assert model == load_embedder(str(other_tiny_checkpoint)).sha256


def test_add_while_another_process_writes_gets_409_and_queries_go_on(served):
    url, map_path, panos = served
    with MapStore.open(map_path, writable=True):  # what a running `ocnn map build` holds
        locked = _add(url, cv2.imencode(".png", photo_panorama(20, (80, 160)))[1].tobytes(),
                      name="late")
        assert _post_image(url, panos / "p2.png", top_k=1).status_code == 200
    assert locked.status_code == 409 and int(locked.headers["Retry-After"]) > 0
    assert "being written by another process" in locked.json()["error"]


def test_openapi_and_health(served):
    url, _, _ = served
    assert httpx.get(f"{url}/healthz").json()["exemplars"] == 8
    paths = httpx.get(f"{url}/openapi.json").json()["paths"]
    assert {"/v1/query", "/v1/query/batch", "/v1/exemplars", "/v1/map"} <= set(paths)
    assert httpx.get(f"{url}/docs").status_code == 200


@pytest.mark.slow
def test_concurrent_map_build_loses_nothing_and_no_query_fails(tmp_path, pano_dir):
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    more = tmp_path / "more"
    more.mkdir()
    for i in range(8, 80):  # three batches of adds; noise keeps them unlike the others' rolls
        noise = np.random.default_rng(i).normal(0, 30, (64, 128, 3))
        write_rgb(more / f"n{i}.png", np.clip(photo_panorama(i) + noise, 0, 255).astype(np.uint8))
    with running_server(map_path) as (url, _):
        builder = subprocess.Popen(
            [sys.executable, "-m", "ocnn_cli", "map", "build", str(more), "--map", str(map_path),
             "--model", "pixels", "-q"], env=_env(), stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)
        statuses, seen = [], set()
        with httpx.Client(base_url=url, timeout=60) as client:
            for k in range(50):
                query = pano_dir / f"p{k % 8}.png"
                response = client.post("/v1/query", params={"top_k": 1},
                                       content=query.read_bytes(),
                                       headers={"Content-Type": "image/png"})
                statuses.append(response.status_code)
                if response.status_code == 200:
                    assert response.json()["exemplar"] == query.name
                seen.add(client.get("/healthz").json()["exemplars"])
        assert builder.wait(300) == 0, builder.stderr.read()
        assert statuses == [200] * 50
        assert httpx.get(f"{url}/healthz").json()["exemplars"] == 80  # no restart needed
        last = _post_image(url, more / "n79.png", top_k=1).json()
        assert last["exemplar"] == "n79.png" and last["feature_distance"] < 1e-4
    assert seen <= {8, 40, 72, 80}  # whole batches only, never a half-written map
    assert _ocnn("map", "verify", "--map", str(map_path)).returncode == 0


@pytest.mark.slow
def test_kill_during_add_leaves_a_map_that_verifies(tmp_path, pano_dir):
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    big = cv2.imencode(".png", cv2.resize(photo_panorama(30), (4096, 2048)))[1].tobytes()
    for delay in (0.05, 0.3):
        with running_server(map_path) as (url, process):
            thread = threading.Thread(target=lambda: _swallow(lambda: _add(url, big, name="x")))
            thread.start()
            time.sleep(delay)
            process.send_signal(signal.SIGKILL)
            process.wait()
            thread.join()
        done = _ocnn("map", "verify", "--map", str(map_path))
        with MapStore.open(map_path) as store:
            assert len(store) in (8, 9)
        problems = done.stderr.splitlines()
        if done.returncode:  # killed after the upload was kept, before its row was committed
            assert done.returncode == 1 and len(problems) == 1, done.stdout + done.stderr
            assert "a kept image no exemplar uses" in problems[0]
            next((map_path / "images").iterdir()).unlink()


def _swallow(call) -> None:
    try:
        call()
    except httpx.TransportError:
        pass


def test_token_and_address_rules(tmp_path, pano_dir):
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    refused = _ocnn("serve", "--map", str(map_path), "--host", "0.0.0.0", "--port", "1")
    assert refused.returncode == 2 and "--token-file" in refused.stderr
    assert "Traceback" not in refused.stderr
    token = tmp_path / "token"
    token.write_text("s3cret-token\n")
    with running_server(map_path, "--token-file", str(token)) as (url, _):
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret-token"}):
            for response in (httpx.get(f"{url}/v1/map", headers=headers),
                             httpx.get(f"{url}/docs", headers=headers),
                             _post_image(url, pano_dir / "p1.png")):
                assert response.status_code == 401 and "bearer" in response.json()["error"]
        good = {"Authorization": "Bearer s3cret-token"}
        assert httpx.get(f"{url}/v1/map", headers=good).json()["exemplars"] == 8
        for scheme in ("bearer", "BEARER"):  # the scheme is case-insensitive (RFC 7235)
            headers = {"Authorization": f"{scheme} s3cret-token"}
            assert httpx.get(f"{url}/v1/map", headers=headers).status_code == 200


def _start(map_path: Path, *extra: str) -> tuple[subprocess.Popen, str]:
    """`ocnn serve --port 0 ...`, and the URL its first line says it listens on."""
    process = subprocess.Popen(
        [sys.executable, "-m", "ocnn_cli", "serve", "--map", str(map_path), "--port", "0",
         *extra], env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    timer = threading.Timer(120, process.kill)  # a server that never speaks fails the test
    timer.start()
    first = process.stdout.readline()
    timer.cancel()
    found = re.search(r"on (http://\S+:(\d+)) ", first)
    assert found and found.group(2) != "0", first
    return process, found.group(1)


def _stop(process: subprocess.Popen) -> str:
    process.send_signal(signal.SIGTERM)
    try:
        return process.communicate(timeout=20)[0]
    except subprocess.TimeoutExpired:
        process.kill()
        return process.communicate()[0]


def _wait_healthy(url: str) -> None:
    for _ in range(600):
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            time.sleep(0.2)
    raise AssertionError(f"{url} did not answer")


def test_serve_prints_the_port_bound_logs_requests_and_refuses_a_port_in_use(tmp_path, pano_dir):
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    process, url = _start(map_path)
    try:
        _wait_healthy(url)
        assert httpx.get(f"{url}/v1/map").status_code == 200
        assert httpx.post(f"{url}/v1/query", content=b"x").status_code == 415
        port = url.rsplit(":", 1)[1]
        taken = _ocnn("serve", "--map", str(map_path), "--port", port)
        assert taken.returncode == 2, taken.stderr
        assert taken.stderr.strip().splitlines() == [
            f"error: cannot listen on http://127.0.0.1:{port}: Address already in use"]
    finally:
        output = _stop(process)
    assert len(re.findall(r'"GET /v1/map" 200 [\d.]+ ms', output)) == 1, output
    assert len(re.findall(r'"POST /v1/query" 415 [\d.]+ ms', output)) == 1, output


def test_serve_on_ipv6_loopback_prints_a_bracketed_url_and_quiet_logs_nothing(tmp_path,
                                                                              pano_dir):
    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback here")
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    process, url = _start(map_path, "--host", "::1", "--quiet")
    try:
        assert url.startswith("http://[::1]:")
        _wait_healthy(url)
        assert httpx.get(f"{url}/v1/map").status_code == 200
    finally:
        output = _stop(process)
    assert "/v1/map" not in output and "/healthz" not in output, output


def test_served_connections_send_without_nagle_delay():
    """`ocnn serve` hands uvicorn its own listening socket, which uvicorn wraps as AF_UNIX, so
    asyncio never sets TCP_NODELAY on the connections: each answer then waited ~40 ms for
    the client's delayed ACK. The listener carries the option, and accepted sockets inherit
    it."""
    from ocnn_cli.commands.serve import listen

    listener = listen("127.0.0.1", 0)
    with listener, socket.create_connection(listener.getsockname()[:2], timeout=5):
        accepted, _ = listener.accept()
        with accepted:
            assert accepted.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
