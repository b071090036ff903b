"""Tests of the exemplar map store (db/): round trips, roll search, locking, crash safety."""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ocnn_cli.db import index as db_index
from ocnn_cli.db.store import MapEmpty, MapError, MapLocked, MapStore

W, D = 20, 8
DIM = W * D
META = {"model": "test", "model_sha256": "0" * 64, "variant": "CLCR", "w": W, "d": D}


def descriptors(n: int, seed: int = 0) -> np.ndarray:
    """n random (w, d) descriptors, each L2-normalised as a whole."""
    z = np.random.default_rng(seed).normal(size=(n, W, D)).astype(np.float32)
    return z / np.linalg.norm(z, axis=(1, 2), keepdims=True)


def rolls(z: np.ndarray) -> np.ndarray:
    """The w rolls z_k = np.roll(z, -k, axis=0) of one descriptor, flattened: (w, w*d)."""
    return np.stack([np.roll(z, -k, axis=0).reshape(-1) for k in range(z.shape[0])])


def records(n: int, prefix: str = "e", start: int = 0) -> list[dict]:
    """Exemplar records named prefix{start}..prefix{start+n-1}."""
    return [
        {"name": f"{prefix}{i}", "sha256": f"sha-{prefix}{i}", "room": "kitchen", "x": float(i)}
        for i in range(start, start + n)
    ]


def make_map(path: Path, n: int) -> np.ndarray:
    """A closed exact map at `path` with n exemplars e0..e{n-1}; returns their descriptors."""
    z = descriptors(n)
    with MapStore.create(path, META, DIM) as store:
        store.add(records(n), z.reshape(n, DIM))
    return z


def brute_force(z: np.ndarray, query: np.ndarray) -> np.ndarray:
    """(N, R) exact distances between every roll of `query` and every stored descriptor."""
    diff = z.reshape(len(z), 1, DIM) - rolls(query)[None]
    return np.sqrt((diff.astype(np.float64) ** 2).sum(-1))


def run_python(code: str, *args: str, drop_root: bool = False) -> subprocess.CompletedProcess:
    """Run `code` in a fresh interpreter; `drop_root` removes root's permission override."""
    command = [sys.executable, "-c", code, *args]
    if drop_root and os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("running as root without setpriv: cannot make a directory read-only")
        command = ["setpriv", "--bounding-set=-dac_override,-dac_read_search", "--", *command]
    return subprocess.run(command, capture_output=True, text=True, timeout=60)


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "map"
    z = make_map(path, 40)
    with MapStore.open(path, writable=True) as store:
        assert len(store) == 40 and store.verify() == []
        assert store.meta["variant"] == "CLCR" and store.meta["dim"] == DIM
        assert store.has_sha256("sha-e5") and not store.has_sha256("nope")
        assert [r["name"] for r in store.get([3, 1])] == ["e3", "e1"]
        assert store.get(["e2"])[0]["x"] == 2.0
        assert store.remove(["e1", "e2"]) == 2
        ids = store.add(records(2, "f"), z[:2].reshape(2, DIM))
        assert ids == [40, 41]  # ids are never reused
        with pytest.raises(MapError, match="not in the map"):
            store.get(["e1"])
    with MapStore.open(path) as store:
        assert not store.writable and len(store) == 40 and store.verify() == []
        assert [r["name"] for r in store.list()][-3:] == ["e39", "f0", "f1"]
        hit = store.search(rolls(z[1]))[0]
        assert store.get([hit.id])[0]["name"] == "f1" and hit.distance < 1e-6  # float64 Gram
        info = store.info()
        assert info["exemplars"] == 40 and info["index"] == "IDMap2,Flat"
        with pytest.raises(MapError, match="read-only"):
            store.add(records(1, "g"), z[:1].reshape(1, DIM))


def test_own_rolls_give_distance_zero_and_the_rotation(tmp_path: Path) -> None:
    z = make_map(tmp_path / "map", 30)
    with MapStore.open(tmp_path / "map") as store:
        for i, shift in [(0, 0), (4, 3), (17, 11), (29, 19)]:
            # the camera turned `shift` bins right: its descriptor is z rolled left by shift
            query = np.roll(z[i], -shift, axis=0)
            hit = store.search(rolls(query), k=3)[0]
            assert hit.id == i and hit.distance < 1e-6
            assert hit.best_roll == (-shift) % W
            assert hit.roll_distances.shape == (W,) and hit.roll_distances[hit.best_roll] < 1e-6


def test_roll_search_matches_brute_force() -> None:
    """FAISS over every roll (IVF maps, and queries whose rows are not one descriptor's
    rolls) is exact on an exact index, even for descriptors without structure."""
    z = descriptors(300)
    index = db_index.new_flat(DIM)
    index.add_with_ids(z.reshape(300, DIM), np.arange(300, dtype=np.int64))
    rng = np.random.default_rng(1)
    queries = descriptors(8, seed=2) * 0.3 + np.roll(z[rng.choice(300, 8)], 7, axis=1)
    batch = db_index.search_rolls(index, np.stack([rolls(q) for q in queries]), 10, None)
    for query, hits in zip(queries, batch, strict=True):
        exact = brute_force(z, query)
        best = exact.min(axis=1)
        order = np.argsort(best, kind="stable")[:10]
        assert [h.id for h in hits] == order.tolist()
        for hit in hits:
            assert hit.distance == pytest.approx(best[hit.id], abs=1e-5)
            assert hit.best_roll == exact[hit.id].argmin()
            np.testing.assert_allclose(hit.roll_distances, exact[hit.id], atol=1e-5)
        single = db_index.search_rolls(index, rolls(query)[None], 10, None)[0]
        assert [h.id for h in single] == [h.id for h in hits]


def test_duplicate_names_leave_the_map_unchanged(tmp_path: Path) -> None:
    path = tmp_path / "map"
    z = make_map(path, 10)
    with MapStore.open(path, writable=True) as store:
        before = store.meta
        with pytest.raises(MapError, match="e3"):
            store.add(records(2, "e", start=3), z[:2].reshape(2, DIM))
        with pytest.raises(MapError, match="repeated"):
            store.add([{"name": "x"}, {"name": "x"}], z[:2].reshape(2, DIM))
        with pytest.raises(MapError, match="unknown fields"):
            store.add([{"name": "y", "colour": 1}], z[:1].reshape(1, DIM))
        with pytest.raises(MapError, match="expected float"):
            store.add([{"name": "y"}], z[:2].reshape(2, DIM))
        assert len(store) == 10 and store.meta == before and store.verify() == []
    with MapStore.open(path) as store:
        assert len(store) == 10 and store.verify() == []


def test_errors_for_missing_empty_and_misused_maps(tmp_path: Path) -> None:
    with pytest.raises(MapError, match="no such directory"):
        MapStore.open(tmp_path / "nowhere")
    (tmp_path / "plain").mkdir()
    with pytest.raises(MapError, match="no map.db"):
        MapStore.open(tmp_path / "plain")
    with MapStore.create(tmp_path / "empty", META, DIM) as store:
        with pytest.raises(MapEmpty, match="empty"):
            store.search(np.zeros((W, DIM), np.float32))
        with pytest.raises(MapError, match="reserved"):
            MapStore.create(tmp_path / "other", {"dim": 3}, DIM)
    with pytest.raises(MapError, match="already exists"):
        MapStore.create(tmp_path / "empty", META, DIM)
    with MapStore.create(tmp_path / "empty", {**META, "note": "hi"}, DIM, exist_ok=True) as store:
        assert store.meta["note"] == "hi"
    with pytest.raises(MapError, match="model_sha256"):
        MapStore.create(tmp_path / "empty", {**META, "model_sha256": "1" * 64}, DIM, exist_ok=True)


LOCK_CHILD = """
import sys
from ocnn_cli.db.store import MapLocked, MapStore
try:
    MapStore.open(sys.argv[1], writable=True)
except MapLocked as e:
    print("LOCKED", e)
else:
    print("OPENED")
with MapStore.open(sys.argv[1]) as reader:
    print("READER", len(reader))
"""


def test_second_writer_gets_map_locked(tmp_path: Path) -> None:
    path = tmp_path / "map"
    make_map(path, 5)
    with MapStore.open(path, writable=True):
        out = run_python(LOCK_CHILD, str(path)).stdout
        assert f"LOCKED {path}: map is being written by another process (pid {os.getpid()})" in out
        assert "READER 5" in out
        with pytest.raises(MapLocked):  # flock also refuses a second open file in this process
            MapStore.open(path, writable=True)
    assert "OPENED" in run_python(LOCK_CHILD, str(path)).stdout


KILL_CHILD = """
import os, signal, sys
import numpy as np
from ocnn_cli.db import store as db_store
from ocnn_cli.db.store import MapStore

path, stage = sys.argv[1], sys.argv[2]
real_write = db_store.write_index

def die(*args):
    os.kill(os.getpid(), signal.SIGKILL)

def write_then_die(index, target):
    real_write(index, target)
    die()

def write_half_then_die(index, target):
    target.write_bytes(b"half an index")
    die()

if stage == "index_written":
    db_store.write_index = write_then_die
elif stage == "mid_write":
    db_store.write_index = write_half_then_die
elif stage == "committed":
    os.replace = die
store = MapStore.open(path, writable=True)
z = np.random.default_rng(5).normal(size=(int(sys.argv[3]), store.dim)).astype(np.float32)
print("ready", flush=True)
batch = 0
while True:
    store.add([{"name": f"n{batch}_{i}"} for i in range(len(z))], z)
    batch += 1
"""


@pytest.mark.parametrize(
    ("stage", "expect_new"),
    [("mid_write", False), ("index_written", False), ("committed", True)],
)
def test_sigkill_mid_add_leaves_old_or_new_map(
    tmp_path: Path, stage: str, expect_new: bool
) -> None:
    path = tmp_path / "map"
    make_map(path, 10)
    child = run_python(KILL_CHILD, str(path), stage, "3")
    assert child.returncode == -signal.SIGKILL, child.stderr
    expected = 13 if expect_new else 10
    with MapStore.open(path) as reader:  # a reader may find a committed, unrenamed index
        assert len(reader) == expected and reader.verify() == []
    with MapStore.open(path, writable=True) as store:
        assert len(store) == expected and store.verify() == []
        assert sorted(path.glob("index.faiss.*")) == []
        assert store.has_sha256("sha-e9")
        store.add(records(1, "after"), descriptors(1).reshape(1, DIM))
    with MapStore.open(path) as store:
        assert len(store) == expected + 1 and store.verify() == []


def test_sigkill_at_random_moments(tmp_path: Path) -> None:
    path = tmp_path / "map"
    make_map(path, 10)
    batch = 4
    for delay in random.Random(0).sample([0.0, 0.005, 0.01, 0.02, 0.04, 0.08], 4):
        child = subprocess.Popen(
            [sys.executable, "-c", KILL_CHILD, str(path), "none", str(batch)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        time.sleep(delay)
        child.kill()
        child.wait()
        with MapStore.open(path, writable=True) as store:
            assert store.verify() == []
            assert (len(store) - 10) % batch == 0
            names = {r["name"] for r in store.list()}
            assert len(names) == len(store)


READ_ONLY_CHILD = """
import sys
import numpy as np
from ocnn_cli.db.store import MapError, MapStore
try:
    MapStore.open(sys.argv[1], writable=True)
except MapError as e:
    print("REFUSED", e)
with MapStore.open(sys.argv[1]) as store:
    z = np.zeros((20, 8), np.float32)
    z[0, 0] = 1
    rolls = np.stack([np.roll(z, -k, axis=0).reshape(-1) for k in range(20)])
    print("SEARCH", len(store.search(rolls, k=3)), store.verify())
"""


def test_read_only_directory(tmp_path: Path) -> None:
    path = tmp_path / "map"
    make_map(path, 10)
    path.chmod(0o555)
    try:
        child = run_python(READ_ONLY_CHILD, str(path), drop_root=True)
    finally:
        path.chmod(0o755)
    assert f"REFUSED {path}: the map is read-only here" in child.stdout, child.stderr
    assert "SEARCH 3 []" in child.stdout, child.stderr


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete", "garbage_db"])
def test_damaged_map_gives_map_error(tmp_path: Path, damage: str) -> None:
    path = tmp_path / "map"
    make_map(path, 20)
    index = path / "index.faiss"
    data = bytearray(index.read_bytes())
    if damage == "truncate":
        index.write_bytes(data[: len(data) // 2])
    elif damage == "flip":
        data[len(data) // 2] ^= 0xFF
        index.write_bytes(data)
    elif damage == "delete":
        index.unlink()
    else:
        (path / "map.db").write_bytes(b"not a database" * 100)
    with pytest.raises(MapError, match=str(path)):
        MapStore.open(path)


def test_verify_reports_damage_found_after_opening(tmp_path: Path) -> None:
    path = tmp_path / "map"
    make_map(path, 20)
    with MapStore.open(path) as store:
        index = path / "index.faiss"
        data = bytearray(index.read_bytes())
        data[-8] ^= 0x01
        index.write_bytes(data)
        assert store.verify() == ["index.faiss sha256 differs from the one in map.db"]
        assert len(store.search(rolls(descriptors(1)[0]), k=3)) == 3  # memory copy still good


def test_ivf_recall_against_exact(tmp_path: Path) -> None:
    n = 20_000
    rng = np.random.default_rng(3)
    centres = rng.normal(size=(1000, DIM)).astype(np.float32)  # a mixture: 20 a cluster
    z = centres[rng.integers(0, 1000, n)] + 0.4 * rng.normal(size=(n, DIM)).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    with MapStore.create(tmp_path / "ivf", META, DIM, index_type="ivf") as store:
        store.add(records(5_000), z[:5_000])
        assert store.info()["index"] == "IDMap2,Flat"  # too few vectors to train yet
        store.add(records(n - 5_000, start=5_000), z[5_000:])
        info = store.info()
        assert info["index"] == f"IVF{info['nlist']},Flat"
        assert 1 <= info["nprobe"] < info["nlist"] // 4  # the tuned IVF prunes
        assert store.remove(["e0"]) == 1
    targets = rng.choice(np.arange(1, n), 200, replace=False)
    noise = rng.normal(size=(200, DIM)).astype(np.float32) * 0.3 / np.sqrt(DIM)
    queries = (z[targets] + noise).reshape(200, W, D)
    shifts = rng.integers(0, W, 200)
    queries = np.stack([np.roll(q, -s, axis=0) for q, s in zip(queries, shifts, strict=True)])
    with MapStore.open(tmp_path / "ivf") as store:
        assert store.verify() == [] and len(store) == n - 1
        hits = store.search_batch(np.stack([rolls(q) for q in queries]), k=1)
    exact = []
    rest = z[1:].astype(np.float32)
    for q in queries:
        d2 = (rest**2).sum(1)[:, None] - 2 * rest @ rolls(q).T + (q**2).sum()
        exact.append(int(d2.min(axis=1).argmin()) + 1)
    recall = np.mean([h[0].id == e for h, e in zip(hits, exact, strict=True)])
    assert recall >= 0.99
    assert np.mean([h[0].best_roll == (-s) % W for h, s in zip(hits, shifts, strict=True)]) > 0.99


def test_ivf_keeps_exact_index_when_data_has_no_clusters(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(db_index, "IVF_MIN_TRAIN", 2_000)
    z = descriptors(2_000, seed=6)  # independent random descriptors: nothing to cluster
    with MapStore.create(tmp_path / "map", META, DIM, index_type="ivf") as store:
        store.add(records(2_000), z.reshape(-1, DIM))
        info = store.info()
        assert info["index"] == "IDMap2,Flat" and info["nprobe"] is None
        assert info["trained_n"] == 2_000
        hit = store.search(rolls(z[5]))[0]
        assert hit.id == 5 and hit.distance < 1e-6


def test_excluded_ids_rank_as_a_map_without_them(tmp_path):
    z = make_map(tmp_path / "m", 60)
    query = np.roll(descriptors(1, seed=5)[0] + 0.5 * z[7], -3, axis=0)
    exact = brute_force(z, query).min(axis=1)
    nearest = np.argsort(exact)[:10]
    with MapStore.open(tmp_path / "m") as store:
        hits = store.search(rolls(query), k=8, exclude=nearest[:4])
        again = store.search(rolls(query), k=8)  # nothing left out: the four come back
    rest = [i for i in np.argsort(exact) if i not in set(nearest[:4])][:8]
    assert [h.id for h in hits] == rest
    np.testing.assert_allclose([h.distance for h in hits], exact[rest], atol=1e-6)
    assert [h.id for h in again][:4] == list(nearest[:4])
    with MapStore.open(tmp_path / "m") as store:  # all but two left out: two hits
        assert len(store.search(rolls(query), k=8, exclude=np.argsort(exact)[2:])) == 2
