"""The service's track resource over real HTTP on loopback: `ocnn serve --workers 2`."""

from __future__ import annotations

import time

import cv2
import httpx
import pytest
from conftest import photo_map, photo_panorama
from test_service import running_server

MAX_TRACKS = 3
IDLE_S = 8


def _png(image) -> bytes:
    ok, data = cv2.imencode(".png", image[..., ::-1])
    return data.tobytes()


@pytest.fixture(scope="module")
def tracked(tmp_path_factory, ruled_checkpoint):
    """Two workers over an 8-exemplar map (x = 0..7 m) whose model can filter, a cap of
    three tracks and an idle timeout of `IDLE_S` (long enough for a frame on a busy machine)."""
    map_path = photo_map(tmp_path_factory.mktemp("tracked"), str(ruled_checkpoint))
    with running_server(map_path, "--workers", "2", "--max-tracks", str(MAX_TRACKS),
                        "--track-idle-s", str(IDLE_S)) as (url, _):
        yield url


def _frame(url: str, track: str, index: int, time_s: float, **params) -> httpx.Response:
    return httpx.post(f"{url}/v1/tracks/{track}/frames", params={"time_s": time_s, **params},
                      content=_png(photo_panorama(index, (80, 160))),
                      headers={"Content-Type": "image/png"}, timeout=60)


def _close_all(url: str, tracks: list[str]) -> None:
    for track in tracks:
        httpx.delete(f"{url}/v1/tracks/{track}", timeout=10)


def test_a_track_answers_filtered_frames_across_workers(tracked):
    url = tracked
    created = httpx.post(f"{url}/v1/tracks", timeout=10)
    assert created.status_code == 201, created.text
    track = created.json()["track"]
    assert created.json()["note"] is None
    try:
        for k in range(6):  # two workers: the frames land on either; the state is shared
            answer = _frame(url, track, k, 0.2 * k, dx=1.0, dy=0.0, dyaw_deg=0.0, top_k=2)
            assert answer.status_code == 200, answer.text
            body = answer.json()
            assert len(body["top"]) == 2 and body["time_s"] == pytest.approx(0.2 * k)
            assert body["filtered"]["note"] is None
        assert body["filtered"]["smoothed"]["time_s"] == pytest.approx(0.4)
        # an older frame is refused by whichever worker gets it
        for _ in range(4):
            late = _frame(url, track, 2, 0.4)
            assert late.status_code == 422 and "not after" in late.json()["error"]
    finally:
        closed = httpx.delete(f"{url}/v1/tracks/{track}", timeout=10)
    assert closed.status_code == 200 and closed.json() == {"track": track, "deleted": True,
                                                           "frames": 6}
    gone = _frame(url, track, 0, 9.0)
    assert gone.status_code == 404 and "is not open" in gone.json()["error"]


def test_bad_frames_get_4xx_never_500(tracked):
    url = tracked
    track = httpx.post(f"{url}/v1/tracks", timeout=10).json()["track"]
    try:
        assert _frame(url, track, 0, 1.0).status_code == 200
        bigger = httpx.post(f"{url}/v1/tracks/{track}/frames", params={"time_s": 1.2},
                            content=_png(photo_panorama(1, (128, 256))),
                            headers={"Content-Type": "image/png"}, timeout=60)
        cases = {
            "size": bigger,
            "nan odometry": _frame(url, track, 1, 1.4, dx="nan", dy=0, dyaw_deg=0),
            "part odometry": _frame(url, track, 1, 1.6, dx=0.1),
            "nan time": _frame(url, track, 1, "nan"),
            "no time": httpx.post(f"{url}/v1/tracks/{track}/frames", content=b"x",
                                  headers={"Content-Type": "image/png"}, timeout=10),
            "not an image": httpx.post(f"{url}/v1/tracks/{track}/frames",
                                       params={"time_s": 2.0}, content=b"not a png",
                                       headers={"Content-Type": "image/png"}, timeout=10),
        }
        for case, response in cases.items():
            assert response.status_code == 422, (case, response.text)
            assert "\n" not in response.json()["error"]
        assert "but this track's frames are 160x80" in cases["size"].json()["error"]
        assert "odometry dx" in cases["nan odometry"].json()["error"]
        assert _frame(url, track, 1, 1.2).status_code == 200  # the track goes on
        unknown = _frame(url, "0123456789abcdef", 0, 1.0)
        assert unknown.status_code == 404
        assert httpx.delete(f"{url}/v1/tracks/nope", timeout=10).status_code == 404
    finally:
        _close_all(url, [track])


def test_the_cap_holds_across_workers_and_idle_tracks_expire(tracked):
    url = tracked
    tracks = []
    try:
        for _ in range(MAX_TRACKS):
            response = httpx.post(f"{url}/v1/tracks", timeout=10)
            assert response.status_code == 201, response.text
            tracks.append(response.json()["track"])
        for _ in range(4):  # whichever worker is asked
            refused = httpx.post(f"{url}/v1/tracks", timeout=10)
            assert refused.status_code == 429
            assert "3 tracks are open" in refused.json()["error"]
            assert refused.headers["Retry-After"]
        httpx.delete(f"{url}/v1/tracks/{tracks.pop()}", timeout=10)
        again = httpx.post(f"{url}/v1/tracks", timeout=10)
        assert again.status_code == 201
        tracks.append(again.json()["track"])
        deadline = time.monotonic() + 3 * IDLE_S
        while (response := httpx.post(f"{url}/v1/tracks", timeout=10)).status_code == 429:
            assert time.monotonic() < deadline, "idle tracks did not expire"
            time.sleep(0.5)
        tracks.append(response.json()["track"])
        assert _frame(url, tracks[0], 0, 1.0).status_code == 404  # expired when idle
    finally:
        _close_all(url, tracks)
