"""The linear assignment problem, solved exactly without SciPy: pure, no I/O.

:func:`linear_sum_assignment` takes the same arguments and gives the same answer as
:func:`scipy.optimize.linear_sum_assignment` on the matrices a robot's planner builds.  A
proxy runs it instead of SciPy's because importing ``scipy.optimize`` costs every robot
process about 37 MiB and half a second (it pulls in ``scipy.sparse``, ``linalg``,
``special`` and ``spatial``), for one small C routine.  Beyond :data:`NUMPY_CELLS` cells
SciPy's compiled routine is faster, and it is used if it is installed.

The method is the shortest augmenting path of Jonker and Volgenant, in the
rectangular form of Crouse (2016): rows are assigned one at a time, each by a
Dijkstra search over the columns on reduced costs ``cost - u - v``, whose dual
variables ``u`` (rows) and ``v`` (columns) stay feasible, so each search ends at
a free column by a shortest path and the final assignment is optimal.  Each step
of a search is a handful of vector operations over the columns not yet scanned.

Ties are broken as SciPy breaks them, so swapping one for the other changes no
plan: the columns are scanned in SciPy's order (last column first, a scanned
column replaced by the last unscanned one), and among equally short paths a free
column wins over an assigned one.
"""

from __future__ import annotations

import numpy as np

__all__ = ["NUMPY_CELLS", "linear_sum_assignment"]

NUMPY_CELLS = 10_000  # matrices up to this many cells are solved here even when SciPy is installed


def linear_sum_assignment(cost: np.ndarray, maximize: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of a minimum (or maximum) total cost assignment, sorted by row.

    Every row of the smaller side is assigned; ``cost`` must be a finite 2-D array.
    """
    c = np.asarray(cost, dtype=np.float64)
    if c.ndim != 2:
        raise ValueError(f"an assignment needs a 2-D cost matrix, got {c.ndim} dimension(s)")
    if not np.all(np.isfinite(c)):
        raise ValueError("an assignment's cost matrix must be finite (no NaN or infinity)")
    if c.size > NUMPY_CELLS:
        try:
            from scipy.optimize import linear_sum_assignment as compiled
        except ImportError:
            pass
        else:
            return compiled(c, maximize=maximize)
    if c.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    transpose = c.shape[1] < c.shape[0]
    if transpose:
        c = c.T
    if maximize:
        c = -c
    col4row = _solve(np.ascontiguousarray(c))
    if transpose:  # rows of the solved matrix are the columns asked for
        order = np.argsort(col4row, kind="stable")
        return col4row[order], order.astype(np.int64)
    return np.arange(col4row.size, dtype=np.int64), col4row


def _solve(cost: np.ndarray) -> np.ndarray:
    """The column of each row (rows <= columns), by one shortest augmenting path per row."""
    nr, nc = cost.shape
    u = np.zeros(nr)
    v = np.zeros(nc)
    col4row = np.full(nr, -1, dtype=np.int64)
    row4col = np.full(nc, -1, dtype=np.int64)
    path = np.full(nc, -1, dtype=np.int64)
    for cur in range(nr):
        shortest = np.full(nc, np.inf)
        scanned_rows = np.zeros(nr, dtype=bool)
        scanned_cols = np.zeros(nc, dtype=bool)
        remaining = np.arange(nc - 1, -1, -1, dtype=np.int64)  # unscanned columns, in scan order
        left = nc
        i = cur
        min_val = 0.0
        sink = -1
        while sink < 0:
            scanned_rows[i] = True
            rem = remaining[:left]
            reduced = min_val + cost[i, rem] - u[i] - v[rem]
            shorter = reduced < shortest[rem]
            path[rem[shorter]] = i
            shortest[rem[shorter]] = reduced[shorter]
            dist = shortest[rem]
            min_val = float(dist.min())
            ties = np.flatnonzero(dist == min_val)
            free = ties[row4col[rem[ties]] < 0]
            index = int(free[-1]) if free.size else int(ties[0])  # a free column ends the search
            j = int(rem[index])
            scanned_cols[j] = True
            if row4col[j] < 0:
                sink = j
            else:
                i = int(row4col[j])
            left -= 1
            remaining[index] = remaining[left]
        # new duals: every scanned row and column moves by how much shorter than the sink it was
        u[cur] += min_val
        others = scanned_rows.copy()
        others[cur] = False
        rows = np.flatnonzero(others)
        u[rows] += min_val - shortest[col4row[rows]]
        v[scanned_cols] -= min_val - shortest[scanned_cols]
        j = sink
        while True:  # flip the path's edges back to the row that started it
            i = int(path[j])
            row4col[j] = i
            col4row[i], j = j, int(col4row[i])
            if i == cur:
                break
    return col4row
