"""Poses from structure from motion: OpenSfM's `reconstruction.json` and COLMAP's models.

One reader a format (`opensfm.py`, `colmap.py`), each giving the registered cameras as
`View` rows (`geometry.py`); `poses.py` turns them into the project's `Pose` rows by
docs/CONVENTIONS.md ("Poses from structure from motion").
"""
