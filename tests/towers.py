"""Small tower builders shared by the tests."""

from __future__ import annotations

from stackcause.tower import Tower, parse_tower

CUBE = 0.05


def column(offsets_x: list[float], size: float = CUBE, mass: float = 0.1, friction: float = 0.5) -> Tower:
    """Cubes stacked bottom to top, block k shifted offsets_x[k] in x."""
    return parse_tower(
        {
            "blocks": [
                {
                    "name": f"b{k}",
                    "size": [size, size, size],
                    "mass": mass,
                    "position": [dx, 0.0, size / 2 + k * size],
                    "friction": friction,
                }
                for k, dx in enumerate(offsets_x)
            ]
        }
    )


def aligned(n: int) -> Tower:
    return column([0.0] * n)
