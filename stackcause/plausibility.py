"""Plausibility of a block's numbers, with hints at the likely unit or convention mistake.

A tower file is in SI units (metres, kilograms) with quaternions ``[x, y, z, w]``.
The commonest mistakes are centimetres or millimetres for metres, grams for
kilograms and a scalar-first ``[w, x, y, z]`` quaternion; each gives numbers the
parser would otherwise take silently (a 5 m block of 0.1 kg) or reject with a
message that does not say why ("tilted 30 degrees"). The checks here are pure
functions the tower parser calls; they never change a value.

Sizes and masses are judged together, by density: below that of air
(:data:`MIN_DENSITY_KG_M3`) a solid block would float away, above that of
osmium (:data:`MAX_DENSITY_KG_M3`) no material is that dense. Either is an error,
with the reading in other units that would be plausible.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from . import geometry
from .errors import InvalidTower

MIN_DENSITY_KG_M3 = 1.2
"""Air at 20 °C: no solid block is lighter than the air it displaces."""

MAX_DENSITY_KG_M3 = 22_600.0
"""Osmium, the densest element."""

ORDER_HINT_FLAT_DEG = 2.0
"""A tilted quaternion gets the order hint when, read scalar-first, it is this close to lying flat."""

_SIZE_UNITS = ((1.0, "metres"), (0.01, "centimetres"), (0.001, "millimetres"))
_MASS_UNITS = ((1.0, "kilograms"), (0.001, "grams"))


def density_kg_m3(size_m: Sequence[float], mass_kg: float) -> float:
    return float(mass_kg) / float(np.prod(size_m))


def unit_reading(size: Sequence[float], mass: float) -> tuple[str, str] | None:
    """The (size unit, mass unit) reading of the numbers that gives a plausible density, SI first; None if none does."""
    for size_scale, size_unit in _SIZE_UNITS:
        for mass_scale, mass_unit in _MASS_UNITS:
            rho = density_kg_m3([s * size_scale for s in size], mass * mass_scale)
            if MIN_DENSITY_KG_M3 <= rho <= MAX_DENSITY_KG_M3:
                return size_unit, mass_unit
    return None


def check_size_and_mass(size: Sequence[float], mass: float, *, field: str) -> None:
    """Refuse a block whose density is impossible, saying which units the numbers look like.

    ``field`` names the block; the error points at its ``size`` or ``mass``, whichever looks wrong."""
    rho = density_kg_m3(size, mass)
    if MIN_DENSITY_KG_M3 <= rho <= MAX_DENSITY_KG_M3:
        return
    dims = " x ".join(f"{s:g}" for s in size)
    what = "lighter than air" if rho < MIN_DENSITY_KG_M3 else f"denser than any material (osmium: {MAX_DENSITY_KG_M3:g})"
    message = (f"a {dims} m block of {mass:g} kg has a density of {rho:.3g} kg/m^3, {what}; "
               "sizes are in metres and masses in kilograms")
    reading = unit_reading(size, mass)
    where = f"{field}.mass" if reading is not None and reading[0] == "metres" else f"{field}.size"
    if reading is not None:
        size_unit, mass_unit = reading
        fix = []
        if size_unit != "metres":
            scale = dict((u, s) for s, u in _SIZE_UNITS)[size_unit]
            fix.append(f"size {list(size)} in {size_unit} is [{', '.join(f'{s * scale:g}' for s in size)}]")
        if mass_unit != "kilograms":
            fix.append(f"mass {mass:g} in grams is {mass * 0.001:g}")
        message += f": did you give {size_unit if size_unit != 'metres' else mass_unit}? " + "; ".join(fix)
    raise InvalidTower(message, field=where, limit=[MIN_DENSITY_KG_M3, MAX_DENSITY_KG_M3])


def oversize_hint(value: float) -> str:
    """For a size over the limit: what it would be in centimetres or millimetres."""
    readings = [f"{unit} {value * scale:g}" for scale, unit in _SIZE_UNITS[1:] if value * scale <= 10.0]
    return f"; sizes are in metres (read as {' or as '.join(readings)} m)" if readings else ""


def quaternion_order_hint(q_xyzw: Sequence[float], flat_tolerance_deg: float) -> str:
    """For a quaternion that leaves the block tilted: a hint if read scalar-first ``[w, x, y, z]`` it lies flat."""
    q = np.asarray(q_xyzw, dtype=float)
    as_wxyz = np.array([q[1], q[2], q[3], q[0]])  # what the writer may have meant, back in [x, y, z, w]
    tilt = math.degrees(float(geometry.tilt_from_vertical_rad(as_wxyz)))
    if tilt > flat_tolerance_deg:
        return ""
    yaw = math.degrees(2.0 * math.atan2(as_wxyz[2], as_wxyz[3])) if abs(as_wxyz[0]) + abs(as_wxyz[1]) < 1e-6 else None
    what = f"a yaw of {yaw:.1f} degrees" if yaw is not None else "a block lying flat"
    fixed = ", ".join(f"{v:.4g}" for v in as_wxyz)
    return (f"; orientation is [x, y, z, w] (scalar last): read as [w, x, y, z] it is {what}, "
            f"which in stackcause's order is [{fixed}]")
