"""The static-equilibrium oracle against hand-computed towers: columns, bridges, cantilevers, levels."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stackcause import equilibrium as eq
from stackcause.tower import load_tower, parse_tower

from .towers import aligned, column

CUBE = 0.05
PRECISION = 2 * eq.MARGIN_PRECISION_M


def tower(*blocks: tuple) -> "parse_tower":
    """Blocks as (name, x, z, size, mass); conditioned, so heights may be rough."""
    return parse_tower({"blocks": [{"name": n, "size": list(s), "mass": m, "position": [x, 0.0, z]}
                                   for n, x, z, s, m in blocks]})


def test_aligned_column_margin_is_half_the_width():
    e = eq.equilibrium(aligned(5))
    assert e.method == "tree" and e.stands and e.margin_m == pytest.approx(0.025)


def test_offset_top_block():
    assert eq.static_margin(column([0, 0.45 * CUBE])) == pytest.approx(0.05 * CUBE)
    assert eq.static_margin(column([0, 0.55 * CUBE])) == pytest.approx(-0.05 * CUBE)
    assert eq.equilibrium(column([0, 0.55 * CUBE])).critical_block == 1


def test_combined_load_can_fail_where_each_block_alone_rests():
    # b1's own centre is over b0, b2's over b1, but b1+b2 together overhang b0.
    e = eq.equilibrium(column([0, 0.02, 0.04]))
    assert e.margin_m == pytest.approx(-0.005) and e.critical_block == 1


def test_symmetric_bridge_margin_is_the_pillars_half_width(examples_dir):
    # a slab on two 5 cm pillars: every patch is a whole 5 x 5 cm face, the load centred between them
    t = tower(("l", -0.04, 0.025, (CUBE,) * 3, 0.1), ("r", 0.04, 0.025, (CUBE,) * 3, 0.1),
              ("slab", 0.0, 0.06, (0.15, CUBE, 0.02), 0.1))
    e = eq.equilibrium(t)
    assert e.method == "lp" and e.stands
    assert e.margin_m == pytest.approx(0.025, abs=PRECISION)
    assert eq.equilibrium(load_tower(examples_dir / "bridge.json")).stands


@pytest.mark.parametrize("cube_x, cube_mass, expected", [
    (0.15, 0.15, 0.075 - 0.15 * 0.15 / 0.35),  # COM of slab + cube 64.3 mm out: 10.7 mm inside the pillar's edge
    (0.14, 0.30, 0.075 - 0.30 * 0.14 / 0.50),  # a heavy cube far out: the whole bridge tips, -9 mm
])
def test_a_cantilevered_bridge_tips_about_its_outer_pillar_edge(cube_x, cube_mass, expected):
    # pillars at +-5 cm (patches 2.5..7.5 cm), a 40 cm slab of 0.2 kg, a cube on its right end (whole on it)
    t = tower(("l", -0.05, 0.025, (CUBE,) * 3, 0.1), ("r", 0.05, 0.025, (CUBE,) * 3, 0.1),
              ("slab", 0.0, 0.06, (0.40, CUBE, 0.02), 0.2), ("load", cube_x, 0.095, (CUBE,) * 3, cube_mass))
    e = eq.equilibrium(t)
    assert e.margin_m == pytest.approx(expected, abs=PRECISION)
    assert e.stands == (expected > 0)
    assert e.critical_block in (1, 2)  # the right pillar on the table, or the slab on the pillars: the same edge


def test_two_blocks_on_one_level_carry_a_block_across_them():
    # two cubes side by side (touching), a cube centred on the joint: each lower cube carries half
    t = tower(("a", -0.025, 0.025, (CUBE,) * 3, 0.1), ("b", 0.025, 0.025, (CUBE,) * 3, 0.1),
              ("top", 0.0, 0.075, (CUBE,) * 3, 0.1))
    patches = eq.find_patches(t)
    assert sorted((p.lower, p.upper, p.kind) for p in patches if p.kind == "side") == [(0, 1, "side")]
    e = eq.equilibrium(t)
    # the top cube's support region is the hull of its two half-patches: 5 x 5 cm, the load at its centre
    assert e.stands and e.margin_m == pytest.approx(0.0125, abs=PRECISION)  # each half-patch is 2.5 cm wide


def test_a_block_beyond_the_joint_of_two_supports_falls():
    # the top cube sits on the right cube only, 3 cm right of the joint: its centre is past b's far edge
    t = tower(("a", -0.025, 0.025, (CUBE,) * 3, 0.1), ("b", 0.025, 0.025, (CUBE,) * 3, 0.1),
              ("top", 0.055, 0.075, (CUBE,) * 3, 0.1))
    assert eq.static_margin(t) == pytest.approx(0.05 - 0.055, abs=PRECISION)


def test_the_linear_program_agrees_with_the_closed_form_on_columns():
    for xs in ([0, 0.01, 0.02], [0, -0.02, 0.004, 0.018], [0, 0.026]):
        t = column(xs)
        patches = eq.find_patches(t)
        assert eq.lp_margin(t, patches) == pytest.approx(eq.static_margin(t), abs=PRECISION)


@settings(max_examples=12, deadline=None)
@given(st.lists(st.floats(-0.02, 0.02), min_size=1, max_size=5))
def test_closed_form_equals_the_linear_program_on_random_columns(steps):
    xs = np.concatenate([[0.0], np.cumsum(steps)])
    t = column(list(xs))
    tree = eq.static_margin(t)
    lp = eq.lp_margin(t, eq.find_patches(t))
    if tree < -0.024:  # beyond the reach of the bisection (a block off its support)
        assert lp <= tree + PRECISION
    else:
        assert lp == pytest.approx(tree, abs=PRECISION)


def test_patch_offsets_move_every_edge():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    np.testing.assert_allclose(eq.offset_polygon(square, -0.25), [[0.25, 0.25], [0.75, 0.25], [0.75, 0.75], [0.25, 0.75]])
    assert len(eq.offset_polygon(square, -0.6)) == 0
    grown = eq.offset_polygon(square, 0.5)
    assert grown.min() == pytest.approx(-0.5) and grown.max() == pytest.approx(1.5)
    segment = np.array([[0.0, 0.0], [0.0, 1.0]])
    np.testing.assert_allclose(eq.offset_polygon(segment, -0.1), [[0, 0.1], [0, 0.9]])


def test_the_oracle_refuses_tilted_blocks():
    t = parse_tower({"blocks": [{"name": "a", "size": [CUBE] * 3, "mass": 0.1, "position": [0, 0, 0.025],
                                 "orientation": [0.0087, 0, 0, 0.99996]}]}, check_physics=False)
    with pytest.raises(ValueError, match="flat-lying"):
        eq.equilibrium(t)


def test_margin_exceeds_agrees_with_the_margin():
    t = tower(("l", -0.05, 0.025, (CUBE,) * 3, 0.1), ("r", 0.05, 0.025, (CUBE,) * 3, 0.1),
              ("slab", 0.0, 0.06, (0.40, CUBE, 0.02), 0.2), ("load", 0.15, 0.095, (CUBE,) * 3, 0.15))
    m = eq.static_margin(t)
    assert eq.margin_exceeds(t, m - 1e-4) and not eq.margin_exceeds(t, m + 1e-4)
    c = column([0, 0.02, 0.04])
    assert eq.margin_exceeds(c, -0.006) and not eq.margin_exceeds(c, -0.004)
