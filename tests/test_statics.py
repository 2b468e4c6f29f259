"""The analytic centre-of-mass rule that the engines are checked against."""

import pytest

from stackcause.statics import static_margin
from stackcause.tower import load_tower

from .towers import aligned, column


def test_aligned_column_margin_is_half_the_width():
    assert static_margin(aligned(5)) == pytest.approx(0.025)


def test_offset_top_block():
    assert static_margin(column([0, 0.45 * 0.05])) == pytest.approx(0.05 * 0.05)
    assert static_margin(column([0, 0.55 * 0.05])) == pytest.approx(-0.05 * 0.05)


def test_combined_load_can_fail_where_each_block_alone_rests():
    # b1's own centre is over b0, b2's over b1, but b1+b2 together overhang b0.
    t = column([0, 0.02, 0.04])
    assert static_margin(t) == pytest.approx(-0.005)


def test_bridges_are_not_covered(examples_dir):
    assert static_margin(load_tower(examples_dir / "bridge.json")) is None
