"""A map in PostgreSQL + pgvector (db/pg_store.py): against a real server started by the
suite (tests/postgres.py), never a mock. The same answers, JSON and errors as a directory map
built from the same panoramas; shared between processes; faults; secrets."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import photo_panorama, write_rgb
from ocnn_cli.db.errors import MapError, MapLocked, MapUnavailable
from ocnn_cli.db.maps import open_store
from ocnn_cli.db.pg_store import PgStore, parse
from test_service import _env, _post_image, running_server
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.descriptors import load_embedder
from ocnn_cli.lab.postgres import PASSWORD, PASSWORD_ROLE, throwaway, wait_for
from ocnn_cli.localize import Localizer
from ocnn_cli.mapping import build_map

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str):
    return runner.invoke(app, list(args))


def _rows(store_rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "added"} for row in store_rows]


def _random(n: int, w: int = 20, d: int = 8, seed: int = 0) -> np.ndarray:
    z = np.random.default_rng(seed).normal(size=(n, w, d)).astype(np.float32)
    return (z / np.linalg.norm(z.reshape(n, -1), axis=1)[:, None, None]).reshape(n, -1)


# ------------------------------------------------------------------------------ the URI


def test_uri_parsing_keeps_libpq_parameters_and_hides_the_password():
    target = parse("postgresql://bob:pa%40ss@db.example:6543/maps?map=floor-2&sslmode=require"
                   "&replica=10.0.0.2:5433")
    assert target.map_name == "floor-2" and target.replica == ("10.0.0.2", "5433")
    assert "pa@ss" not in target.shown and "pa%40ss" not in target.shown
    assert target.shown.startswith("postgresql://bob@db.example:6543/maps?")
    assert "sslmode=require" in target.conninfo and "map=" not in target.conninfo
    assert "replica" not in target.conninfo and "connect_timeout=5" in target.conninfo
    assert target.scrub("failed for pa@ss") == "failed for ***"
    hidden = parse("postgresql://bob@h/db?map=a&password=topsecret")
    assert "topsecret" not in hidden.shown and "topsecret" in hidden.conninfo


@pytest.mark.parametrize("uri, problem", [
    ("postgresql://u@h/db", "no map named"),
    ("postgresql://u@h/db?map=a b", "map name"),
    ("postgresql://u@h/db?map=" + "x" * 64, "map name"),
    ("postgresql://u@h/db?map=a&replica=nohost", "replica must be HOST:PORT"),
])
def test_bad_uris_are_one_line_errors(uri, problem):
    with pytest.raises(MapError, match=problem):
        parse(uri)
    result = _cli("map", "info", "--map", uri)
    assert result.exit_code == 2 and problem in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_an_unreachable_database_is_exit_2_one_line(pg_cluster):
    from ocnn_cli.lab.postgres import free_port

    uri = f"postgresql://postgres@127.0.0.1:{free_port()}/x?map=a&connect_timeout=2"
    with pytest.raises(MapUnavailable):
        open_store(uri)
    for command in (["map", "info"], ["map", "list"], ["map", "verify"]):
        result = _cli(*command, "--map", uri)
        assert result.exit_code == 2, result.output
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "cannot reach the database" in lines[0], lines
    missing = _cli("map", "info", "--map", pg_cluster.uri("postgres", map="nothere"))
    assert missing.exit_code == 2 and "no map here" in missing.stderr
    tls = _cli("map", "info", "--map", pg_cluster.uri("postgres", map="a", sslmode="require"))
    assert tls.exit_code == 2 and "SSL" in tls.stderr  # libpq got sslmode (no TLS here)
    assert len(tls.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------ the same as a directory map


def test_cli_build_query_remove_verify_match_a_directory_map(tmp_path, pano_dir, pg_map,
                                                             tiny_checkpoint):
    directory = tmp_path / "map"
    for where in (str(directory), pg_map):
        built = _cli("map", "build", str(pano_dir), "--map", where, "--model",
                     str(tiny_checkpoint))
        assert built.exit_code == 0, built.output
        assert "added 8" in built.stdout
    again = _cli("map", "build", str(pano_dir), "--map", pg_map)
    assert again.exit_code == 0 and "added 0, already there 8" in again.stdout
    queries = tmp_path / "q"
    queries.mkdir()
    for i in (2, 5):
        write_rgb(queries / f"q{i}.png", np.roll(photo_panorama(i), 9, axis=1))
    answers = {}
    for where in (str(directory), pg_map):
        result = _cli("query", str(queries), "--map", where, "--json", "--top-k", "8")
        assert result.exit_code == 0, result.output
        answers[where] = [json.loads(line) for line in result.stdout.splitlines()]
    for a, b in zip(answers[str(directory)], answers[pg_map], strict=True):
        assert [m["exemplar"] for m in a["top"]] == [m["exemplar"] for m in b["top"]]
        np.testing.assert_allclose([m["feature_distance"] for m in a["top"]],
                                   [m["feature_distance"] for m in b["top"]], atol=1e-5)
        np.testing.assert_allclose([m["rotation_deg"] for m in a["top"]],
                                   [m["rotation_deg"] for m in b["top"]], atol=1e-3)
        assert {k: v for k, v in a.items() if k != "top"}.keys() == b.keys() - {"top"}
    listed = {where: [json.loads(r) for r in _cli("map", "list", "--map", where,
                                                  "--json").stdout.splitlines()]
              for where in (str(directory), pg_map)}
    assert _rows(listed[str(directory)]) == _rows(listed[pg_map])
    info = {where: json.loads(_cli("map", "info", "--map", where, "--json").stdout)
            for where in (str(directory), pg_map)}
    for key in ("model", "model_sha256", "variant", "w", "d", "dim", "fine_dim", "exemplars"):
        assert info[str(directory)][key] == info[pg_map][key], key
    other = _cli("map", "build", str(pano_dir), "--map", pg_map, "--model", "pixels")
    mine = _cli("map", "build", str(pano_dir), "--map", str(directory), "--model", "pixels")
    assert other.exit_code == mine.exit_code == 2
    assert other.stderr.replace(pg_map, "MAP") == mine.stderr.replace(str(directory), "MAP")
    for where in (str(directory), pg_map):
        assert _cli("map", "remove", "p3.png", "--map", where).exit_code == 0
        unknown = _cli("map", "remove", "p3.png", "--map", where)
        assert unknown.exit_code == 2 and "not in the map: 'p3.png'" in unknown.stderr
        verified = _cli("map", "verify", "--map", where)
        assert verified.exit_code == 0, verified.output
    assert json.loads(_cli("map", "info", "--map", pg_map, "--json").stdout)["exemplars"] == 7


def test_search_with_exclusions_equals_the_exhaustive_search(tmp_path, pg_map):
    from ocnn_cli.db.hits import rescore
    from ocnn_cli.db.store import MapStore

    z = _random(400)
    records = [{"name": f"e{i}"} for i in range(400)]
    meta = {"w": 20, "d": 8}
    with PgStore.create(pg_map, meta, 160) as pg, MapStore.create(tmp_path / "m", meta,
                                                                   160) as embedded:
        pg.add(records, z)
        embedded.add(records, z)
        rng = np.random.default_rng(1)
        picked = rng.choice(400, 30)
        queries = z[picked].reshape(30, 20, 8)
        queries = queries + 0.01 * rng.normal(size=queries.shape).astype(np.float32)
        rolled = np.stack([np.roll(queries, -k, axis=1) for k in range(20)], axis=1)
        rolled = rolled.reshape(30, 20, 160)
        exclude = list(range(0, 400, 3))
        pg.per_roll = pg.shortlist = pg.probes = 400  # every list, the whole map: exact
        kept = np.array([i for i in range(400) if i % 3])  # the exhaustive search: rescore
        exhaustive = [rescore(q, kept, z[kept], 5) for q in rolled]  # (the store shortlists)
        for got, want in zip(pg.search_batch(rolled, 5, exclude), exhaustive, strict=True):
            assert [h.id for h in got] == [h.id for h in want]
            assert all(h.id % 3 for h in got)
            np.testing.assert_allclose([h.distance for h in got], [h.distance for h in want],
                                       atol=1e-5)
            assert [h.best_roll for h in got] == [h.best_roll for h in want]
        pg.per_roll, pg.shortlist = 2, 10  # the bands find each query's own exemplar, turned
        hits = pg.search_batch(rolled, 1)
        assert [h[0].id for h in hits] == picked.tolist()
        assert pg.verify() == []


# ------------------------------------------------------------------- through the API


def test_api_add_query_remove_and_rebuild_keep_images_in_the_database(pano_dir, pg_map,
                                                                      tiny_checkpoint):
    build_map(pano_dir, pg_map, load_embedder(str(tiny_checkpoint)))
    window = photo_panorama(23)[:, ::-1].copy()
    with Localizer.open(pg_map) as one, Localizer.open(pg_map) as two:
        before = two.query(window).best
        assert before.name != "window"
        assert one.add(window, "window")
        assert not one.add(window, "window-again")
        seen = two.query(window)  # the other Localizer, at its next query
        assert seen.best.name == "window" and seen.best.feature_distance < 1e-5
        assert two.held_as(window) == "window"
        with pytest.raises(MapLocked), open_store(pg_map, writable=True), \
                open_store(pg_map, writable=True):
            pass
    rebuilt = _cli("map", "build", str(pano_dir), "--map", pg_map, "--rebuild")
    assert rebuilt.exit_code == 0, rebuilt.output
    assert "kept 1 added through the API" in rebuilt.stdout
    with Localizer.open(pg_map) as localizer:
        assert localizer.query(window).best.name == "window"
        assert localizer.verify() == []
        assert localizer.remove(["window"]) == 1
        assert localizer.verify() == []
    with open_store(pg_map) as store:
        assert len(store) == 8
        names = [r[0] for r in store._conn.execute(
            "select name from ocnn_maps where name like %s", [store._target.map_name + "%"])]
    assert names == [store._target.map_name]  # no staging map left
    with PgStore.open(pg_map) as store, store._conn.cursor() as cur:
        cur.execute("select count(*) from ocnn_images where map_id = %s", [store._map_id])
        assert cur.fetchone()[0] == 0  # the removed exemplar's kept image went with it


KILL_MID_ADD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from ocnn_cli.db.pg_store import PgStore

    def stalled(self, conn, values):  # the rows are inserted, the commit has not happened
        original(self, conn, values)
        print("inserted", flush=True)
        time.sleep(60)

    original, PgStore._insert = PgStore._insert, stalled
    store = PgStore.open(sys.argv[1], writable=True)
    z = np.random.default_rng(5).normal(size=(40, 160)).astype(np.float32)
    store.add([{"name": f"k{i}"} for i in range(40)], z)
""")


def test_a_writer_killed_mid_add_leaves_no_partial_exemplar(pg_map):
    with PgStore.create(pg_map, {"w": 20, "d": 8}, 160) as store:
        store.add([{"name": "first"}], _random(1))
    child = subprocess.Popen([sys.executable, "-c", KILL_MID_ADD, pg_map], env=_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "inserted", child.stderr.read()
        child.send_signal(signal.SIGKILL)
        child.wait(20)
    finally:
        if child.poll() is None:
            child.kill()
    with PgStore.open(pg_map) as store:
        assert [r["name"] for r in store.list()] == ["first"]
        assert store.verify() == []
        assert wait_for(lambda: _lock_free(pg_map))  # the lock went with the connection


ADD_AND_VANISH = textwrap.dedent("""
    import os, sys
    import numpy as np
    from ocnn_cli.db.pg_store import PgStore
    z = np.random.default_rng(7).normal(size=(300, 160)).astype(np.float32)
    store = PgStore.create(sys.argv[1], {"w": 20, "d": 8}, 160)
    store.add([{"name": f"e{i}"} for i in range(300)], z)
    os._exit(0)  # committed, never closed: as a build killed before its end
""")


def test_the_band_index_is_built_when_a_writer_closes_or_next_opens(pg_map):
    """A map whose writer vanished after its adds has no index: searches scan its bands
    exactly; the next writer's open builds the index, and each exemplar turned still finds
    itself, at the right roll."""
    from ocnn_cli.db.hits import rescore

    subprocess.run([sys.executable, "-c", ADD_AND_VANISH, pg_map], env=_env(), check=True)
    z = np.random.default_rng(7).normal(size=(300, 160)).astype(np.float32)
    queries = np.stack([np.roll(z[:20].reshape(20, 20, 8), -k, axis=1)
                        for k in range(20)], axis=1).reshape(20, 20, 160)
    queries = np.roll(queries, 3, axis=1)  # each exemplar turned: its best roll is 3
    want = [[h.id for h in rescore(q, np.arange(300), z, 3)] for q in queries]
    with PgStore.open(pg_map) as pg:
        assert pg.info()["index"].startswith("exact scan")
        assert [[h.id for h in hits] for hits in pg.search_batch(queries, 3)] == want
        assert pg.verify() == []
    PgStore.open(pg_map, writable=True).close()
    with PgStore.open(pg_map) as pg:
        assert pg.info()["index"].startswith("IVFFlat")
        best = [hits[0] for hits in pg.search_batch(queries, 1)]
    assert [(h.id, h.best_roll) for h in best] == [(i, 3) for i in range(20)]


def _lock_free(uri: str) -> bool:
    try:
        PgStore.open(uri, writable=True).close()
    except MapLocked:
        return False
    return True


def test_schema_versions_newer_are_refused_and_older_upgraded(pg_cluster):
    uri = pg_cluster.new_database("ocnn_versions") + "?map=a"
    PgStore.create(uri, {"w": 1}, 4).close()  # version 0 (no tables) -> 1
    pg_cluster.execute("update ocnn_schema set version = 99", "ocnn_versions")
    with pytest.raises(MapError, match="schema is version 99, newer than this"):
        PgStore.open(uri)


def test_look_alikes_under_the_rotation_invariant_key_do_not_hide_the_answer(pg_map):
    """300 decoys are the query's place with each channel turned on its own: the same
    rotation-invariant key (|DFT| along the rolls) as the place itself, but far from it at
    every heading. Schema 1's key shortlist (its top 200 by key) held only decoys; the roll
    band keeps the phases, so the place is found at the store's own depths."""
    from ocnn_cli.db.roll_key import roll_key

    rng = np.random.default_rng(3)
    place = rng.normal(size=(20, 8)).astype(np.float32)
    decoys = np.stack([np.stack([np.roll(place[:, c], int(rng.integers(1, 20)))
                                 for c in range(8)], axis=1) for _ in range(300)])
    exemplar = place + 0.02 * rng.normal(size=place.shape).astype(np.float32)
    z = np.concatenate([decoys, exemplar[None]])
    keys = roll_key(z)
    key_order = np.argsort(((keys - roll_key(place)) ** 2).sum(1))
    assert 300 not in key_order[:200]  # the key ranks every decoy first
    query = np.roll(place, -7, axis=0)  # the same place, the camera turned by 7 columns
    rolls = np.stack([np.roll(query, -k, axis=0) for k in range(20)]).reshape(20, 160)
    with PgStore.create(pg_map, {"w": 20, "d": 8}, 160) as pg:
        pg.add([{"name": f"e{i}"} for i in range(301)], z.reshape(301, 160))
    with PgStore.open(pg_map) as pg:  # through the IVFFlat index the writer built
        assert pg.info()["index"].startswith("IVFFlat")
        best = pg.search(rolls, 1)[0]
    assert best.id == 300 and best.best_roll == 13  # (13 + 7) % 20 = 0: the exemplar's heading


def test_a_schema_1_map_is_upgraded_to_bands_and_answers_as_before(pg_cluster):
    """A map written by schema 1 (the roll key in column ``key``, under ``ocnn_key_ID``)
    gets bands computed from its vectors at the first writable open, and searches and
    verifies as a new one."""
    from ocnn_cli.db.hits import rescore
    from ocnn_cli.db.roll_key import roll_key

    uri = pg_cluster.new_database("ocnn_schema1") + "?map=old"
    z = _random(120, seed=5)
    with PgStore.create(uri, {"w": 20, "d": 8}, 160) as pg:
        pg.add([{"name": f"e{i}"} for i in range(120)], z)
        map_id = pg._map_id
    keys = ", ".join(f"({i}, '{json.dumps(k.tolist())}')" for i, k in
                     enumerate(roll_key(z.reshape(120, 20, 8))))
    for statement in (
            f"drop index ocnn_band_{map_id}",
            "alter table ocnn_exemplars rename column band to key",
            f"update ocnn_exemplars e set key = v.key::vector from (values {keys}) v(id, key) "
            "where e.id = v.id",
            f"create index ocnn_key_{map_id} on ocnn_exemplars using hnsw "
            f"((key::vector(88)) vector_l2_ops) where map_id = {map_id}",
            "update ocnn_schema set version = 1"):
        pg_cluster.execute(statement, "ocnn_schema1")
    with pytest.raises(MapError, match="schema is version 1; open the map for writing"):
        PgStore.open(uri)
    PgStore.open(uri, writable=True).close()
    rolls = np.stack([np.roll(z[:10].reshape(10, 20, 8), -k, axis=1)
                      for k in range(20)], axis=1).reshape(10, 20, 160)
    with PgStore.open(uri) as pg:
        assert pg.verify() == []
        for q, got in zip(rolls, pg.search_batch(rolls, 3), strict=True):
            assert [h.id for h in got] == [h.id for h in rescore(q, np.arange(120), z, 3)]
    indexes = [r[0] for r in pg_cluster.execute(
        "select indexname from pg_indexes where tablename = 'ocnn_exemplars'", "ocnn_schema1")]
    assert f"ocnn_band_{map_id}" in indexes and f"ocnn_key_{map_id}" not in indexes


# ------------------------------------------------------ replicas, faults and secrets


@pytest.fixture(scope="module")
def own_cluster():
    """A server of this module's own, to stop and start (the session's keeps running)."""
    with throwaway("ocnn-pg-own-") as cluster:
        yield cluster


def test_reads_go_to_a_streaming_replica(own_cluster, pano_dir, tiny_checkpoint):
    uri = own_cluster.new_database("fleet") + "?map=floor"
    build_map(pano_dir, uri, load_embedder(str(tiny_checkpoint)))
    replica = own_cluster.standby(own_cluster.data.parent / "replica").start()
    try:
        assert replica.execute("select pg_is_in_recovery()") == [(True,)]
        read_uri = f"{uri}&replica=127.0.0.1:{replica.port}"
        window = photo_panorama(23)[:, ::-1].copy()
        with Localizer.open(read_uri) as reader:
            assert reader.query(window).best.name != "window"
            with Localizer.open(uri) as writer:
                assert writer.add(window, "window")  # to the primary
            assert wait_for(lambda: reader.query(window).best.name == "window")
            own_cluster.stop()  # the primary goes: the replica still answers
            try:
                assert reader.query(window).best.name == "window"
                assert reader.info()["exemplars"] == 9
                with Localizer.open(read_uri) as late:  # opened with the primary down
                    assert late.query(window).best.name == "window"
                with pytest.raises(MapUnavailable):
                    Localizer.open(uri).close()
            finally:
                own_cluster.start()
    finally:
        replica.stop()


def test_database_down_mid_run_is_503_then_recovers_without_restart(own_cluster, pano_dir,
                                                                    tiny_checkpoint):
    uri = own_cluster.new_database("outage") + "?map=floor"
    build_map(pano_dir, uri, load_embedder(str(tiny_checkpoint)))
    image = pano_dir / "p4.png"
    with running_server(uri) as (url, _):
        assert _post_image(url, image).json()["exemplar"] == "p4.png"
        own_cluster.stop()
        try:
            down = _post_image(url, image)
            assert down.status_code == 503 and down.headers["Retry-After"]
            assert "database is unavailable" in down.json()["error"]
            assert httpx.get(f"{url}/healthz").status_code == 503
            cli = _cli("query", str(image), "--map", uri)
            assert cli.exit_code == 2 and len(cli.stderr.strip().splitlines()) == 1
        finally:
            own_cluster.start()
        back = _post_image(url, image)
        assert back.status_code == 200 and back.json()["exemplar"] == "p4.png"


def test_a_password_is_never_shown(own_cluster, pano_dir, tiny_checkpoint, tmp_path):
    own_cluster.new_database("secrets")
    own_cluster.execute(f"create role {PASSWORD_ROLE} login password '{PASSWORD}'")
    own_cluster.execute(f"grant all on database secrets to {PASSWORD_ROLE}")
    own_cluster.execute(f"grant all on schema public to {PASSWORD_ROLE}", "secrets")
    base = f"postgresql://{PASSWORD_ROLE}:{PASSWORD}@127.0.0.1:{own_cluster.port}/secrets"
    uri = f"{base}?map=floor"
    seen = []
    built = _cli("map", "build", str(pano_dir), "--map", uri, "--model", str(tiny_checkpoint))
    assert built.exit_code == 0, built.output
    seen += [built.output]
    for command in (["map", "info", "--json"], ["map", "list"], ["map", "verify"]):
        result = _cli(*command, "--map", uri)
        assert result.exit_code == 0, result.output
        seen.append(result.output)
    assert json.loads(seen[1])["path"] == f"postgresql://{PASSWORD_ROLE}@127.0.0.1:" \
                                          f"{own_cluster.port}/secrets?map=floor"
    wrong = _cli("map", "info", "--map", uri.replace(PASSWORD, PASSWORD + "x"))
    assert wrong.exit_code == 2 and "password authentication failed" in wrong.stderr
    seen += [wrong.output, _cli("map", "info", "--map", f"{base}?map=nothere").output]
    os.environ["PGPASSWORD"] = PASSWORD
    try:  # from the environment: works, and never shown either
        bare = uri.replace(f":{PASSWORD}@", "@")
        result = _cli("map", "info", "--map", bare, "--json")
        assert result.exit_code == 0 and json.loads(result.stdout)["exemplars"] == 8
        seen.append(result.output)
    finally:
        del os.environ["PGPASSWORD"]
    with running_server(uri, log=True) as (url, process):
        seen.append(json.dumps(httpx.get(f"{url}/v1/map").json()))
        seen.append(_post_image(url, pano_dir / "p1.png").text)
        own_cluster.stop()
        try:
            seen.append(_post_image(url, pano_dir / "p1.png").text)
        finally:
            own_cluster.start()
        process.send_signal(signal.SIGTERM)
        seen.append(process.communicate(timeout=30)[0])
    assert "database is unavailable" in seen[-2]
    assert all(PASSWORD not in text for text in seen), [t for t in seen if PASSWORD in t]


def test_a_track_on_a_database_map_sees_another_process_add(pano_dir, pg_map, tiny_checkpoint):
    from ocnn_cli.models.poses import Pose

    from ocnn_cli.tracking import Tracking

    build_map(pano_dir, pg_map, load_embedder(str(tiny_checkpoint)))
    window = photo_panorama(23)[:, ::-1].copy()
    with Localizer.open(pg_map) as reader, Localizer.open(pg_map) as writer:
        tracking = Tracking(reader)
        assert "window" not in tracking.exemplars()[1]
        seen = reader.snapshot()
        assert writer.add(window, "window", Pose(name="window", x=9.0, y=0.0))
        assert tracking.exemplars()[1].keys() == {f"p{i}.png" for i in range(8)}  # no query
        assert reader.query(window).best.name == "window"  # it reads the new generation
        assert reader.snapshot() != seen
        assert tracking.exemplars()[1]["window"]["x"] == 9.0
