"""Per-sample convexity on the candidate lattice: exact integer hull tests for convex imputation (pure).

For one sample k (one true tower S0 and one actuation draw Wa, shared by every
candidate) the static centre-of-mass rule makes the set of commanded positions
where the tower stands convex, for a fixed yaw. Candidates of one yaw sit on an
integer lattice (column i, row j) that is an affine image of their positions, so
convexity is tested exactly in integer lattice coordinates:

- stood: x lies in the convex hull of the positions simulated as stood;
- fell: some position c simulated as fell lies in conv(stood positions + x),
  i.e. x is beyond c on a ray from the stood hull through c.
"""

from __future__ import annotations

import numpy as np


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def lattice_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise hull vertices of integer points (collinear points dropped)."""
    pts = sorted(set(map(tuple, np.asarray(points, dtype=np.int64).tolist())))
    if len(pts) <= 2:
        return np.array(pts, dtype=np.int64).reshape(-1, 2)

    def cross(o: tuple, a: tuple, b: tuple) -> int:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple] = []
    for q in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(q)
    upper: list[tuple] = []
    for q in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(q)
    hull = lower[:-1] + upper[:-1]
    return np.array(hull if len(hull) >= 2 else pts[:1], dtype=np.int64).reshape(-1, 2)


def in_hull(hull: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Which integer points x (m, 2) lie in the convex hull with vertices ``hull`` (boundary included)."""
    x = np.asarray(x, dtype=np.int64).reshape(-1, 2)
    if len(hull) == 0:
        return np.zeros(len(x), dtype=bool)
    if len(hull) == 1:
        return np.all(x == hull[0], axis=1)
    if len(hull) == 2:
        a, b = hull
        d = b - a
        return (_cross(d, x - a) == 0) & ((x - a) @ d >= 0) & ((x - b) @ (-d) >= 0)
    inside = np.ones(len(x), dtype=bool)
    for i in range(len(hull)):
        a, b = hull[i], hull[(i + 1) % len(hull)]
        inside &= _cross(b - a, x - a) >= 0
    return inside


def in_shadow(hull: np.ndarray, c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Points x (other than c) with c in conv(hull + x): beyond c as seen from the hull (c outside it)."""
    x = np.asarray(x, dtype=np.int64).reshape(-1, 2)
    d = c[None, :] - hull  # directions from the hull's vertices through c
    cr = _cross(d[:, None, :], d[None, :, :])  # cr[i, j] = cross(d_i, d_j)
    right = np.flatnonzero(np.all(cr >= 0, axis=1))  # every other direction counter-clockwise of it
    left = np.flatnonzero(np.all(cr <= 0, axis=1))
    if not len(right) or not len(left):
        return np.zeros(len(x), dtype=bool)
    dr, dl = d[right[0]], d[left[0]]
    v = x - c[None, :]
    out = (_cross(dr, v) >= 0) & (_cross(v, dl) >= 0) & np.any(v != 0, axis=1)
    if _cross(dr, dl) == 0:  # one direction: a ray, not a line
        out &= v @ dr > 0
    return out


def in_any_shadow(hull: np.ndarray, cs: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Points x in the shadow (:func:`in_shadow`) of any of the points ``cs`` (m, 2) at once: the union of the
    per-point shadows, exactly (integer arithmetic)."""
    x = np.asarray(x, dtype=np.int64).reshape(-1, 2)
    cs = np.asarray(cs, dtype=np.int64).reshape(-1, 2)
    if not len(cs) or not len(x) or not len(hull):
        return np.zeros(len(x), dtype=bool)
    d = cs[:, None, :] - hull[None, :, :]  # (F, H, 2): directions from the hull's vertices through each c
    cr = _cross(d[:, :, None, :], d[:, None, :, :])  # (F, H, H)
    right, left = np.all(cr >= 0, axis=2), np.all(cr <= 0, axis=2)  # (F, H)
    ok = right.any(axis=1) & left.any(axis=1)
    f = np.arange(len(cs))
    dr, dl = d[f, np.argmax(right, axis=1)], d[f, np.argmax(left, axis=1)]  # the first such direction, as in_shadow
    v = x[None, :, :] - cs[:, None, :]  # (F, U, 2)
    out = (_cross(dr[:, None, :], v) >= 0) & (_cross(v, dl[:, None, :]) >= 0) & np.any(v != 0, axis=2)
    ray = _cross(dr, dl) == 0  # one direction: a ray, not a line
    out &= ~ray[:, None] | (np.sum(v * dr[:, None, :], axis=2) > 0)
    return (out & ok[:, None]).any(axis=0)
