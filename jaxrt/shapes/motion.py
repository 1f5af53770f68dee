"""Moving primitives (motion blur): a pose at time tau in [0, 1] is the linear interpolation of the
start and end poses. Static scenes keep (and read) only the start pose, so they pay nothing."""

from __future__ import annotations

ROW_WIDTH = 9  # a primitive's packed row: a triangle's three vertices; a sphere uses the first four floats
MOTION_ROW_WIDTH = 2 * ROW_WIDTH  # pose at time 0, then at time 1


def pose_at(start_rows, end_rows, k, time, moving: bool):
    """Row k of a primitive table at `time`; static scenes read (and keep) only the start rows."""
    if not moving:
        return start_rows[k]
    return start_rows[k] + time * (end_rows[k] - start_rows[k])


def row_at_time(row, time):
    """A packed row's geometry at `time`: moving rows (start then end pose) are interpolated; static
    rows (and the id column the structures append) are returned as they are."""
    if row.shape[-1] < MOTION_ROW_WIDTH:
        return row
    return [row[k] + time * (row[ROW_WIDTH + k] - row[k]) for k in range(ROW_WIDTH)]
