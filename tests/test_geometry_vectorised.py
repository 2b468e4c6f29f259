"""settle_heights over all pairs at once gives bit for bit what the pair-by-pair loop gave."""

from __future__ import annotations

import numpy as np
import pytest

from stackcause import geometry
from stackcause.noise import SensorNoise, perturb_poses
from stackcause.tower import parse_tower


def reference_settle(sizes, poses, beside=None):
    """The former pair-by-pair settle_heights, kept here as the reference."""
    poses = np.array(poses, dtype=float, copy=True)
    single = poses.ndim == 2
    if single:
        poses = poses[None]
    n = poses.shape[1]
    sizes = np.asarray(sizes, dtype=float)
    q = poses[..., 3:7]
    hz = geometry.half_height(sizes[None], q)
    axes = geometry.footprint_axes(sizes[None], q)
    xy = poses[..., :2]
    top = np.zeros(poses.shape[:2])
    for i in range(n):
        if beside is not None:
            for _ in range(4):
                moved = False
                for j in np.flatnonzero(beside[i, :i]):
                    depth, direction = geometry.separation(xy[:, i], axes[:, i], xy[:, j], axes[:, j])
                    push = depth > geometry.OVERLAP_EPS_M
                    if np.any(push):
                        xy[push, i] += direction[push] * depth[push, None]
                        moved = True
                if not moved:
                    break
        base = np.zeros(poses.shape[0])
        for j in range(i):
            if beside is not None and beside[i, j]:
                continue
            depth = geometry.footprint_overlap_depth(xy[:, i], axes[:, i], xy[:, j], axes[:, j])
            base = np.where(depth > geometry.OVERLAP_EPS_M, np.maximum(base, top[:, j]), base)
        poses[:, i, 2] = base + hz[:, i]
        top[:, i] = base + 2 * hz[:, i]
    return poses[0] if single else poses


def column(n, offsets=None):
    offsets = offsets if offsets is not None else [0.004 * ((-1) ** k) * (k % 3) for k in range(n)]
    return parse_tower({"blocks": [{"name": f"b{k}", "size": [0.05, 0.05, 0.05], "mass": 0.1,
                                    "position": [offsets[k], 0.0, 0.025 + 0.05 * k]} for k in range(n)]})


def side_by_side():
    """Two levels of three blocks side by side, a bridge on top, a yawed block: every branch of settle_heights."""
    blocks = []
    for level in range(2):
        for k in range(3):
            blocks.append({"name": f"l{level}{k}", "size": [0.05, 0.05, 0.05], "mass": 0.1,
                           "position": [0.05 * k, 0.0, 0.025 + 0.05 * level]})
    blocks.append({"name": "bridge", "size": [0.15, 0.05, 0.02], "mass": 0.2, "position": [0.05, 0.0, 0.11]})
    blocks.append({"name": "yawed", "size": [0.04, 0.06, 0.03], "mass": 0.1, "position": [0.05, 0.01, 0.135],
                   "orientation": [0.0, 0.0, 0.3826834, 0.9238795]})
    return parse_tower({"blocks": blocks})


def listed_out_of_height_order():
    """A column, then a block on the table beside it, then one on the column's top: the last block's support is
    not the block listed just before it (the case the column shortcut must hand to the full check)."""
    blocks = [{"name": f"c{k}", "size": [0.05, 0.05, 0.05], "mass": 0.1, "position": [0.0, 0.0, 0.025 + 0.05 * k]}
              for k in range(4)]
    blocks.append({"name": "aside", "size": [0.05, 0.05, 0.05], "mass": 0.1, "position": [0.2, 0.0, 0.025]})
    blocks.append({"name": "cap", "size": [0.05, 0.05, 0.05], "mass": 0.1, "position": [0.003, 0.0, 0.225]})
    return parse_tower({"blocks": blocks})


@pytest.mark.parametrize("tower", [column(2), column(5), column(20), side_by_side(), listed_out_of_height_order()],
                         ids=["2", "5", "20", "levels", "out-of-order"])
@pytest.mark.parametrize("sigma", [0.0, 0.003, 0.02])
def test_settle_heights_is_bit_identical_to_the_pair_loop(tower, sigma):
    noise = SensorNoise.isotropic(sigma, 0.05 if sigma else 0.0)
    idx = np.arange(300)
    poses = np.broadcast_to(tower.poses, (len(idx),) + tower.poses.shape)
    if sigma:
        poses = perturb_poses(poses, noise.draw(9, "sensor", idx, tower.n_blocks))
    beside = geometry.same_level(tower.sizes, tower.poses)
    for b in (beside if beside.any() else None, None):
        new = geometry.settle_heights(tower.sizes, poses, b)
        old = reference_settle(tower.sizes, poses, b)
        np.testing.assert_array_equal(new, old)
        assert new.tobytes() == old.tobytes()
    if tower.n_blocks == 6 and not sigma:  # the cap lands on the column, not on the block listed before it
        assert new[0, 5, 2] == pytest.approx(0.225)
    single = geometry.settle_heights(tower.sizes, poses[3], beside if beside.any() else None)
    assert single.tobytes() == reference_settle(tower.sizes, poses[3], beside if beside.any() else None).tobytes()


def test_pushed_blocks_carry_the_blocks_above_them_where_they_now_are():
    """A block pushed sideways by its neighbour changes what it carries above it: the upper block lands on it only
    where it ended up (the reference computed overlaps against the moved footprint too)."""
    tower = side_by_side()
    beside = geometry.same_level(tower.sizes, tower.poses)
    rng = np.random.default_rng(3)
    poses = np.broadcast_to(tower.poses, (500,) + tower.poses.shape).copy()
    poses[..., :2] += rng.normal(0, 0.02, poses[..., :2].shape)
    new = geometry.settle_heights(tower.sizes, poses, beside)
    assert new.tobytes() == reference_settle(tower.sizes, poses, beside).tobytes()
    assert not np.array_equal(new[..., :2], poses[..., :2])  # some blocks were pushed



def test_pairwise_overlap_depth_equals_the_pair_function_bit_for_bit():
    rng = np.random.default_rng(5)
    n, N = 7, 200
    sizes = rng.uniform(0.02, 0.08, (n, 3))
    q = rng.normal(size=(N, n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[:5] = [0, 0, 0, 1]  # flat ones too
    xy = rng.normal(0, 0.04, (N, n, 2))
    axes = geometry.footprint_axes(sizes[None], q)
    axes[0, 2, 1] = 0.0  # a degenerate axis (zero length)
    depth = geometry.pairwise_overlap_depth(xy, axes)
    for i in range(n):
        for j in range(n):
            ref = geometry.footprint_overlap_depth(xy[:, i], axes[:, i], xy[:, j], axes[:, j])
            assert depth[:, i, j].tobytes() == ref.tobytes(), (i, j)
