"""A robot's odometry log (`ocnn query --sequence --odometry FILE.csv`).

The CSV has columns ``time_s,dx,dy,dyaw_deg``: each row is the motion since the row before,
in the robot's frame at that row (docs/CONVENTIONS.md: ``dx`` metres forward, ``dy`` metres
to the right, ``dyaw_deg`` degrees clockwise). The motion between two frames is the
composition of the rows in between.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ocnn_cli.models.poses import PosesError, parse_number, read_pose_lines
from ocnn_cli.models.tracking import Odometry

COLUMNS = ("time_s", "dx", "dy", "dyaw_deg")


class OdometryLog:
    """Odometry increments by time, read and checked (one-line PosesError naming the row)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise PosesError(f"{self.path}: no such odometry file")
        rows = read_pose_lines(self.path, required=COLUMNS)
        values = [[parse_number(self.path, line, row, column, True) for column in COLUMNS]
                  for line, row in rows]
        if not values:
            raise PosesError(f"{self.path}: no odometry rows")
        table = np.asarray(values, np.float64)
        if (np.diff(table[:, 0]) <= 0).any():
            line = rows[int(np.flatnonzero(np.diff(table[:, 0]) <= 0)[0]) + 1][0]
            raise PosesError(f"{self.path}:{line}: time_s must increase from row to row")
        self.times = table[:, 0]
        self.increments = [Odometry(*map(float, row[1:])) for row in table]

    def between(self, start_s: float, end_s: float) -> Odometry | None:
        """The motion from ``start_s`` to ``end_s``: the rows with times in (start, end];
        None where the log does not cover the span (the filter then goes by time alone)."""
        if start_s < self.times[0] or end_s > self.times[-1]:
            return None
        first, last = np.searchsorted(self.times, [start_s, end_s], side="right")
        total = Odometry(0.0, 0.0, 0.0)
        for increment in self.increments[first:last]:
            total = total.then(increment)
        return total
