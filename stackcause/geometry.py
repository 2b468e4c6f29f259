"""Vectorised rigid-block geometry: quaternions, footprints, support, resting heights.

Quaternions are ``[x, y, z, w]``. Every function takes arrays whose leading
axes are batch axes (samples, blocks), so the coordinator can settle thousands
of sampled towers in one call.
"""

from __future__ import annotations

import numpy as np

# Two footprints support each other only if they overlap by more than this
# (in metres, along the separating-axis test's weakest axis): edge contact holds nothing.
OVERLAP_EPS_M = 1e-6


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)``."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply b, then a)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=float), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def yaw_quat(yaw_rad: np.ndarray) -> np.ndarray:
    """Quaternions of rotations by ``yaw_rad`` about world z."""
    half = 0.5 * np.asarray(yaw_rad, dtype=float)
    out = np.zeros(half.shape + (4,))
    out[..., 2] = np.sin(half)
    out[..., 3] = np.cos(half)
    return out


def apply_yaw(q: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Rotate orientations ``q`` by ``yaw_rad`` about the world z axis."""
    return quat_multiply(yaw_quat(yaw_rad), q)


def tilt_from_vertical_rad(q: np.ndarray) -> np.ndarray:
    """How far a block is from lying flat on one of its faces."""
    zrow = np.abs(quat_to_matrix(q)[..., 2, :])
    return np.arccos(np.clip(zrow.max(axis=-1), -1.0, 1.0))


def half_height(size: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Half of the vertical extent of the rotated box (its AABB in z)."""
    r = quat_to_matrix(q)
    return 0.5 * np.sum(np.abs(r[..., 2, :]) * np.asarray(size, dtype=float), axis=-1)


def footprint_axes(size: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The two horizontal half-axes ``(..., 2, 2)`` of a block's footprint in xy.

    For a block lying on a face, these are the two local axes that are not
    vertical, scaled by half the block's extent along them.
    """
    r = quat_to_matrix(q)
    size = np.broadcast_to(np.asarray(size, dtype=float), r.shape[:-2] + (3,))
    vertical = np.argmax(np.abs(r[..., 2, :]), axis=-1)
    # The two remaining local axes, in increasing index order.
    others = np.array([[1, 2], [0, 2], [0, 1]])[vertical]  # (..., 2)
    cols = np.take_along_axis(r[..., :2, :], others[..., None, :], axis=-1)  # (..., 2(xy), 2(axis))
    half = 0.5 * np.take_along_axis(size, others, axis=-1)  # (..., 2)
    axes = np.swapaxes(cols, -1, -2) * half[..., None]  # (..., 2(axis), 2(xy))
    return axes


def footprint_corners(center_xy: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Corners ``(..., 4, 2)`` counter-clockwise of footprints."""
    u, v = axes[..., 0, :], axes[..., 1, :]
    c = np.asarray(center_xy, dtype=float)
    corners = np.stack([c + u + v, c - u + v, c - u - v, c + u - v], axis=-2)
    # Make the winding counter-clockwise whatever the handedness of u, v.
    cross = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    flip = cross < 0
    if np.any(flip):
        corners = np.where(flip[..., None, None], corners[..., ::-1, :], corners)
    return corners


def footprint_overlap_depth(c1: np.ndarray, a1: np.ndarray, c2: np.ndarray, a2: np.ndarray) -> np.ndarray:
    """Separating-axis overlap of two rectangles in xy (batched).

    Returns the smallest projected overlap over the four candidate axes: positive
    when the rectangles share area, zero or negative when they only touch or are
    apart. ``c`` is ``(..., 2)``, ``a`` the half-axes ``(..., 2, 2)``.
    """
    return separation(c1, a1, c2, a2, with_direction=False)[0]


def same_level(sizes: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """``(n, n)`` bool: which pairs of blocks of one tower ``(n, 7)`` stand side by side on one level.

    Two blocks are on one level when their vertical extents overlap by more than half the lower of
    the two (a block resting on another shares at most the few millimetres of perception error with
    it). Such pairs never carry each other; :func:`settle_heights` keeps them apart sideways instead.
    """
    sizes = np.asarray(sizes, dtype=float)
    poses = np.asarray(poses, dtype=float)
    hz = half_height(sizes, poses[:, 3:7])
    bottom, top = poses[:, 2] - hz, poses[:, 2] + hz
    shared = np.minimum(top[:, None], top[None, :]) - np.maximum(bottom[:, None], bottom[None, :])
    beside = shared > 0.5 * np.minimum(2 * hz[:, None], 2 * hz[None, :])
    np.fill_diagonal(beside, False)
    return beside


def settle_heights(sizes: np.ndarray, poses: np.ndarray, beside: np.ndarray | None = None) -> np.ndarray:
    """Drop every block onto whatever supports it, bottom to top.

    ``sizes`` is ``(n, 3)``; ``poses`` is ``(N, n, 7)`` (or ``(n, 7)``). Block i
    comes to rest on the highest top face among the blocks listed before it
    whose footprint overlaps its own, or on the table. x, y and orientation are
    kept; z is recomputed from the rotated vertical extent. Returns new poses.

    ``beside`` (``(n, n)`` bool, :func:`same_level` of the tower the poses were
    drawn around) names pairs of side-by-side blocks: they never carry each
    other, and where their footprints overlap (sensor noise drawn towards each
    other) the later-listed block is moved sideways, along the shallowest
    separating axis, until the two just touch. Without it every overlap carries.
    """
    poses = np.array(poses, dtype=float, copy=True)
    single = poses.ndim == 2
    if single:
        poses = poses[None]
    n = poses.shape[1]
    sizes = np.asarray(sizes, dtype=float)
    q = poses[..., 3:7]
    hz = half_height(sizes[None], q)  # (N, n)
    axes = footprint_axes(sizes[None], q)  # (N, n, 2, 2)
    xy = poses[..., :2]
    N = poses.shape[0]
    top = np.zeros((N, n))
    below_max = np.zeros(N)  # the highest top among blocks 0..i-2 (the table: 0)
    # Block i usually rests on block i-1 (a column): where i-1 carries it and no block listed before i-1 is
    # higher, nothing else can carry it higher, so only the other samples check every block below (bit for bit
    # the pair-by-pair maximum: the values skipped are never above it). All i-1 pairs in one call.
    carried_by_previous = footprint_overlap_depth(xy[:, 1:], axes[:, 1:], xy[:, :-1], axes[:, :-1]) > OVERLAP_EPS_M
    pushed = np.zeros(n, dtype=bool)
    for i in range(n):
        moved_any = False
        if beside is not None:
            for _ in range(4):  # a few passes for chains of neighbours
                moved = False
                for j in np.flatnonzero(beside[i, :i]):
                    depth, direction = separation(xy[:, i], axes[:, i], xy[:, j], axes[:, j])
                    push = depth > OVERLAP_EPS_M
                    if np.any(push):
                        xy[push, i] += direction[push] * depth[push, None]
                        moved = moved_any = True
                if not moved:
                    break
        pushed[i] = moved_any
        base = np.zeros(N)
        if i >= 2:
            below_max = np.maximum(below_max, top[:, i - 2])
        if i:
            if beside is not None and beside[i, i - 1]:
                simple = np.zeros(N, dtype=bool)
            else:
                if pushed[i] or pushed[i - 1]:  # precomputed before one of them was moved sideways
                    carried_by_previous[:, i - 1] = footprint_overlap_depth(
                        xy[:, i], axes[:, i], xy[:, i - 1], axes[:, i - 1]) > OVERLAP_EPS_M
                simple = carried_by_previous[:, i - 1] & (top[:, i - 1] >= below_max)
                base[simple] = top[simple, i - 1]
            rest = np.flatnonzero(~simple)
            if rest.size:
                depth = footprint_overlap_depth(xy[rest, i, None], axes[rest, i, None], xy[rest, :i], axes[rest, :i])
                carries = depth > OVERLAP_EPS_M
                if beside is not None:
                    carries &= ~beside[None, i, :i]
                base[rest] = np.max(np.where(carries, top[rest, :i], 0.0), axis=1)
        poses[:, i, 2] = base + hz[:, i]
        top[:, i] = base + 2 * hz[:, i]
    return poses[0] if single else poses


def pairwise_overlap_depth(xy: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """``(N, n, n)``: :func:`footprint_overlap_depth` of footprint i (row) against footprint j (column) for every pair
    of the ``n`` footprints ``xy`` ``(N, n, 2)``, ``axes`` ``(N, n, 2, 2)`` at once, bit for bit the same values.

    Each block's unit axes and every block's projected half-extent on them are computed once per block pair
    rather than once per pair and axis (the oracle's support graph and the engine's snapping check every pair)."""
    ax, ay = axes[..., 0], axes[..., 1]  # (N, n, 2 axes)
    norm = np.sqrt(ax * ax + ay * ay)
    safe = np.where(norm > 0, norm, 1.0)
    ux, uy = ax / safe, ay / safe  # (N, n, 2): unit axis k of block c
    # proj[b, c, k]: half-extent of footprint b projected on unit axis k of footprint c
    a0x, a0y = ax[:, :, None, 0, None], ay[:, :, None, 0, None]
    a1x, a1y = ax[:, :, None, 1, None], ay[:, :, None, 1, None]
    vx, vy = ux[:, None], uy[:, None]
    proj = np.abs(a0x * vx + a0y * vy) + np.abs(a1x * vx + a1y * vy)  # (N, n(b), n(c), 2)
    own = np.diagonal(proj, axis1=1, axis2=2).swapaxes(-1, -2)  # (N, n, 2): b on its own axes
    dx = xy[:, :, None, 0] - xy[:, None, :, 0]  # (N, n(i), n(j)): centre i minus centre j
    dy = xy[:, :, None, 1] - xy[:, None, :, 1]
    dx, dy = dx[..., None], dy[..., None]
    # on i's axes: i's own half-extent + j's on i's axis (proj[j, i]); on j's: i's on j's axis + j's own
    on_i = own[:, :, None] + proj.swapaxes(1, 2) - np.abs(dx * ux[:, :, None] + dy * uy[:, :, None])
    on_j = proj + own[:, None] - np.abs(dx * ux[:, None] + dy * uy[:, None])
    return np.minimum(np.minimum(on_i[..., 0], on_i[..., 1]), np.minimum(on_j[..., 0], on_j[..., 1]))


def separation(c1: np.ndarray, a1: np.ndarray, c2: np.ndarray, a2: np.ndarray,
               with_direction: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Shallowest separating-axis overlap of footprints 1 and 2 (batched, like
    :func:`footprint_overlap_depth`), and the unit xy direction ``(..., 2)`` that
    moves footprint 1 out of footprint 2 by that much (None without ``with_direction``).

    Written out in x and y components (a sum over two components is their one addition, a norm the root of
    it), so the values are those of the vector form, with a fraction of its numpy calls: this runs once per
    pair of blocks on every request and every sampled batch."""
    c1 = np.asarray(c1, dtype=float)
    c2 = np.asarray(c2, dtype=float)
    a1 = np.asarray(a1, dtype=float)
    a2 = np.asarray(a2, dtype=float)
    dx, dy = c1[..., 0] - c2[..., 0], c1[..., 1] - c2[..., 1]
    p0x, p0y, p1x, p1y = a1[..., 0, 0], a1[..., 0, 1], a1[..., 1, 0], a1[..., 1, 1]
    q0x, q0y, q1x, q1y = a2[..., 0, 0], a2[..., 0, 1], a2[..., 1, 0], a2[..., 1, 1]
    shape = np.broadcast_shapes(dx.shape, p0x.shape, q0x.shape)
    depth = np.full(shape, np.inf)
    ux_best = np.ones(shape) if with_direction else None
    uy_best = np.zeros(shape) if with_direction else None
    for ax, ay in ((p0x, p0y), (p1x, p1y), (q0x, q0y), (q1x, q1y)):
        norm = np.sqrt(ax * ax + ay * ay)
        safe = np.where(norm > 0, norm, 1.0)
        ux, uy = ax / safe, ay / safe
        r1 = np.abs(p0x * ux + p0y * uy) + np.abs(p1x * ux + p1y * uy)
        r2 = np.abs(q0x * ux + q0y * uy) + np.abs(q1x * ux + q1y * uy)
        along = dx * ux + dy * uy
        overlap = r1 + r2 - np.abs(along)
        if not with_direction:
            depth = np.minimum(depth, overlap)
            continue
        better = (overlap < depth) & (norm > 0)
        depth = np.where(better, overlap, depth)
        sign = np.where(along >= 0, 1.0, -1.0)
        ux_best = np.where(better, sign * ux, ux_best)
        uy_best = np.where(better, sign * uy, uy_best)
    if not with_direction:
        return depth, None
    return depth, np.stack([ux_best, uy_best], axis=-1)



def polygon_clip(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Intersection of two convex counter-clockwise polygons (Sutherland-Hodgman)."""
    output = [tuple(p) for p in subject]
    m = len(clip)
    for k in range(m):
        if not output:
            break
        a, b = clip[k], clip[(k + 1) % m]
        edge = b - a

        def inside(p: tuple[float, float]) -> bool:
            return edge[0] * (p[1] - a[1]) - edge[1] * (p[0] - a[0]) >= -1e-12

        def cross_point(p: tuple[float, float], q: tuple[float, float]) -> tuple[float, float]:
            p_arr, q_arr = np.asarray(p), np.asarray(q)
            dp = q_arr - p_arr
            denom = edge[0] * dp[1] - edge[1] * dp[0]
            t = (edge[1] * (p_arr[0] - a[0]) - edge[0] * (p_arr[1] - a[1])) / denom
            return tuple(p_arr + t * dp)

        inp, output = output, []
        for idx in range(len(inp)):
            cur, prev = inp[idx], inp[idx - 1]
            if inside(cur):
                if not inside(prev):
                    output.append(cross_point(prev, cur))
                output.append(cur)
            elif inside(prev):
                output.append(cross_point(prev, cur))
    return np.array(output, dtype=float).reshape(-1, 2)


def polygon_area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (Andrew's monotone chain)."""
    pts = sorted(set(map(tuple, np.round(np.asarray(points, dtype=float), 12))))
    if len(pts) <= 2:
        return np.array(pts, dtype=float).reshape(-1, 2)

    def cross(o: tuple, a: tuple, b: tuple) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1], dtype=float)


def signed_distance_inside(point: np.ndarray, poly: np.ndarray) -> float | np.ndarray:
    """Distance from ``point`` to the boundary of a convex CCW polygon; negative outside.

    ``point`` is ``(2,)`` (returns a float) or ``(m, 2)`` (returns ``(m,)``). Outside
    the polygon the magnitude is the distance to the nearest edge's supporting line.
    """
    pts = np.asarray(point, dtype=float)
    flat = pts.reshape(-1, 2)
    if len(poly) < 3:
        best = np.full(len(flat), -np.inf)
    else:
        best = np.full(len(flat), np.inf)
        for k in range(len(poly)):
            a, b = poly[k], poly[(k + 1) % len(poly)]
            edge = b - a
            length = float(np.hypot(edge[0], edge[1]))
            if length == 0:
                continue
            # Signed distance to the supporting line of this edge; positive inside.
            best = np.minimum(best, (edge[0] * (flat[:, 1] - a[1]) - edge[1] * (flat[:, 0] - a[0])) / length)
    return float(best[0]) if pts.ndim == 1 else best
