"""The service's open tracks (ocnn_cli/track_store.py): cap, idle expiry, all-or-nothing."""

from __future__ import annotations

import time

import pytest
from ocnn_cli.models.tracking import TrackError

from ocnn_cli.track_store import TooManyTracks, TrackStore, UnknownTrack


def test_the_cap_counts_every_process_tracks(tmp_path):
    one = TrackStore(tmp_path / "tracks.db", max_tracks=2)
    other = TrackStore(tmp_path / "tracks.db", max_tracks=2)  # another worker's connection
    first, second = one.create(), other.create()
    with pytest.raises(TooManyTracks, match="2 tracks are open"):
        one.create()
    assert other.delete(first) == 0 and one.count() == 1
    assert one.create() != second


def test_idle_tracks_expire_and_frames_keep_them(tmp_path):
    store = TrackStore(tmp_path / "tracks.db", idle_s=0.5)
    kept, idle = store.create(), store.create()
    for _ in range(3):
        time.sleep(0.3)
        store.touch(kept)
    with pytest.raises(UnknownTrack, match="idle over 0.5 s"):
        store.touch(idle)
    store.touch(kept)


def test_a_failed_step_leaves_the_state_as_it_was(tmp_path):
    store = TrackStore(tmp_path / "tracks.db")
    track = store.create()
    with store.update(track) as state:
        state.admit(1.0, (8, 16), 5.0)
    with pytest.raises(TrackError), store.update(track) as state:
        state.admit(2.0, (8, 16), 5.0)
        state.admit(0.5, (8, 16), 5.0)  # out of order: the whole step is undone
    with store.update(track) as state:
        assert (state.frames, state.last_time_s) == (1, 1.0)
    with pytest.raises(UnknownTrack):
        store.delete("nope")
