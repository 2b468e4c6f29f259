"""The calibration suites: towers whose static verdict is known, to hold the engines to.

Every generator is a pure function of its seed and returns :class:`SuiteTower` rows: the tower as it
is *observed* (what a client would send: possibly tilted, possibly off by microns) and the tower the
engines get (the observation after :func:`stackcause.conditioning.condition_observation`). The verdict
the engines are held to is the static-equilibrium oracle's (:mod:`stackcause.equilibrium`) on the
conditioned tower; ``bench/fidelity.py`` runs the suites.

Suites (``SUITES``):

- ``columns``: columns of 2-10 blocks, cubes only or mixed sizes (narrow under wide, slabs), offsets
  along a random direction per interface plus a lean, scaled to a target static margin drawn
  log-uniformly from 0.5-25% of the critical width, either sign;
- ``yawed``: the same with every block turned by yaw (sd 4 degrees), frictions 0.3-0.9 per tower;
- ``tilted``: towers of ``columns`` observed with every block tilted 0.001-2 degrees about a random
  horizontal axis, heights seated on the rotated extents (what perception reports);
- ``bridges``: slabs across two pillars (cubes, bars or stacks), with a load block on the slab placed
  anywhere from the middle to beyond the outer pillar edge (cantilevers on both sides of the limit), and
  a second level of pillars on some;
- ``levels``: two or three blocks side by side on one level (touching), blocks straddling the joints
  at random offsets;
- ``sides``: bars and slabs lying on their sides or ends in columns, scaled to target margins;
- ``frictions``: columns with every block's friction drawn from 0.15-1.0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from stackcause import equilibrium, geometry
from stackcause.conditioning import Tolerances, condition_observation
from stackcause.tower import Tower, parse_tower

DENSITY = 800.0  # kg/m^3: a 5 cm cube is 0.1 kg
KINDS = {
    "cube": (0.05, 0.05, 0.05),
    "slab": (0.06, 0.06, 0.02),
    "thin": (0.05, 0.05, 0.02),
    "wide": (0.08, 0.08, 0.04),
    "narrow": (0.04, 0.04, 0.04),
    "bar": (0.08, 0.04, 0.03),
}
TILTS_DEG = (0.001, 0.01, 0.1, 0.5, 1.0, 2.0)
OBSERVED = Tolerances()


@dataclass(frozen=True)
class SuiteTower:
    suite: str
    label: str
    observed: Tower  # as a client would send it
    tower: Tower  # conditioned: what the engines simulate
    margin_m: float  # the oracle's static margin of ``tower``
    width_m: float  # the critical block's smaller footprint width

    @property
    def relative_margin(self) -> float:
        return self.margin_m / self.width_m

    @property
    def stands(self) -> bool:
        return self.margin_m > 0


def _block(name: str, kind: str, xy: tuple[float, float] = (0.0, 0.0), z: float = 0.0, yaw: float = 0.0,
           friction: float = 0.5, lie: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
           size: tuple[float, float, float] | None = None) -> dict:
    size = size or KINDS[kind]
    q = geometry.quat_multiply(geometry.yaw_quat(yaw), np.asarray(lie, dtype=float))
    return {"name": name, "size": list(size), "mass": DENSITY * float(np.prod(size)), "friction": friction,
            "position": [float(xy[0]), float(xy[1]), z], "orientation": [float(v) for v in q]}


def _settled(blocks: list[dict], beside: np.ndarray | None = None) -> Tower:
    """The blocks dropped onto each other bottom to top (``beside``: pairs on one level)."""
    raw = parse_tower({"blocks": blocks}, check_physics=False)
    return raw.with_poses(geometry.settle_heights(raw.sizes, raw.poses, beside))


def _row(suite: str, label: str, observed: Tower, tower: Tower | None = None) -> SuiteTower:
    tower = tower or condition_observation(observed, OBSERVED).tower
    e = equilibrium.equilibrium(tower, critical=True)
    b = e.critical_block if e.critical_block is not None else 0
    width = float(min(equilibrium.footprint_widths(tower)[b]))
    return SuiteTower(suite, label, observed, tower, e.margin_m, width)


def _scaled_column(kinds: list[str], rng: np.random.Generator, target_rel: float, *, yaw_sd: float = 0.0,
                   frictions: list[float] | None = None, lies: list | None = None) -> Tower:
    """A column of ``kinds``, offsets along a random direction per interface plus a lean, scaled by
    bisection until its static margin is ``target_rel`` of the critical width."""
    n = len(kinds)
    yaw = rng.normal(0.0, yaw_sd, n) if yaw_sd else np.zeros(n)
    lean_dir = rng.normal(size=2)
    if rng.random() < 0.4:
        lean_dir = np.array([1.0, 0.0])
    lean_dir /= np.linalg.norm(lean_dir)
    steps = rng.normal(size=(n, 2)) * 0.5 + lean_dir[None, :] * np.linspace(0.2, 1.0, n)[:, None]
    steps[0] = 0.0
    frictions = frictions or [0.5] * n
    lies = lies or [(0.0, 0.0, 0.0, 1.0)] * n

    def build(scale: float) -> Tower:
        xy = np.cumsum(steps * scale, axis=0)
        return _settled([_block(f"{k}{i}", k, tuple(xy[i]), yaw=float(yaw[i]), friction=frictions[i], lie=lies[i])
                         for i, k in enumerate(kinds)])

    def rel(scale: float) -> float:
        t = build(scale)
        if any(sup != ([None] if i == 0 else [i - 1]) for i, sup in enumerate(equilibrium.supports(t))):
            return -math.inf  # offsets so large that a block misses the one below: no longer this column
        return equilibrium.equilibrium(t).relative_margin(t)

    lo, hi = 0.0, 0.01
    while rel(hi) > target_rel and hi < 1.0:
        hi *= 2
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if rel(mid) > target_rel else (lo, mid)
    return build(0.5 * (lo + hi))


def _target(rng: np.random.Generator) -> float:
    return float(np.exp(rng.uniform(math.log(0.005), math.log(0.25))) * rng.choice([-1.0, 1.0]))


def _kinds(rng: np.random.Generator, n: int, mixed: bool) -> list[str]:
    if not mixed:
        return ["cube"] * n
    pool = ["cube", "slab", "thin", "wide", "narrow"]
    kinds = list(rng.choice(pool, size=n))
    if n >= 2 and rng.random() < 0.5:
        k = int(rng.integers(0, n - 1))
        kinds[k], kinds[k + 1] = "narrow", "wide"
    if len(set(kinds)) < 2:
        kinds[-1] = "slab" if kinds[-1] != "slab" else "cube"
    return kinds


def columns(count: int, seed: int = 0) -> list[SuiteTower]:
    rng = np.random.default_rng([seed, 1])
    out = []
    for i in range(count):
        n = int(rng.integers(2, 11))
        mixed = i % 2 == 1
        target = _target(rng)
        t = _scaled_column(_kinds(rng, n, mixed), rng, target)
        out.append(_row("columns", f"{'mixed' if mixed else 'cubes'} n={n} target={target:+.3f}", t))
    return out


def yawed(count: int, seed: int = 0) -> list[SuiteTower]:
    rng = np.random.default_rng([seed, 2])
    out = []
    for i in range(count):
        n = int(rng.integers(2, 9))
        mixed = i % 2 == 1
        mu = float(rng.uniform(0.3, 0.9))
        target = _target(rng)
        t = _scaled_column(_kinds(rng, n, mixed), rng, target, yaw_sd=math.radians(4.0), frictions=[mu] * n)
        out.append(_row("yawed", f"{'mixed' if mixed else 'cubes'} n={n} yaw sd 4 deg mu={mu:.2f}", t))
    return out


def tilt_observation(tower: Tower, tilt_deg: float, rng: np.random.Generator) -> Tower:
    """The tower as perception might report it: every block tilted ``tilt_deg`` about a random horizontal
    axis, each seated on the rotated extents of the (tilted) block below."""
    poses = tower.poses.copy()
    for i in range(tower.n_blocks):
        phi = rng.uniform(0, 2 * math.pi)
        axis = np.array([math.cos(phi), math.sin(phi), 0.0])
        half = math.radians(tilt_deg) / 2
        poses[i, 3:7] = geometry.quat_multiply(np.r_[axis * math.sin(half), math.cos(half)], poses[i, 3:7])
    return tower.with_poses(geometry.settle_heights(tower.sizes, poses))


def tilted(count_per_tilt: int, seed: int = 0) -> list[SuiteTower]:
    rng = np.random.default_rng([seed, 3])
    base = columns(count_per_tilt, seed=seed + 1000)
    out = []
    for tilt in TILTS_DEG:
        for row in base:
            observed = tilt_observation(row.tower, tilt, rng)
            out.append(_row("tilted", f"{row.label} tilt={tilt:g} deg", observed))
    return out


def _targeted(build: Callable[[float], Tower], target_m: float, lo: float, hi: float, steps: int = 18) -> Tower:
    """``build(x)`` for the x in [lo, hi] whose static margin is nearest ``target_m``, by bisection
    (the margin falls as x grows: a load moved outwards)."""
    def above(x: float) -> bool:
        return equilibrium.margin_exceeds(build(x), target_m)

    if above(hi):
        return build(hi)
    if not above(lo):
        return build(lo)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if above(mid) else (lo, mid)
    return build(0.5 * (lo + hi))


def bridges(count: int, seed: int = 0) -> list[SuiteTower]:
    """Slabs across two pillars with a load on the slab, moved outwards until the static margin is a
    target (tipping about the outer pillar edge, or the load about the slab's end)."""
    rng = np.random.default_rng([seed, 4])
    out = []
    for i in range(count):
        pillar = str(rng.choice(["cube", "bar", "narrow", "stack"]))
        gap = float(rng.uniform(0.01, 0.06))  # clear span between the pillars
        pk = "cube" if pillar == "stack" else pillar
        psize = KINDS[pk]
        px = psize[0] / 2 + gap / 2
        base = []
        for side, sx in (("l", -px), ("r", px)):
            base.append(_block(f"{side}0", pk, (sx, 0.0)))
            if pillar == "stack":
                base.append(_block(f"{side}1", pk, (sx, 0.0)))
        reach = px + psize[0] / 2  # outer pillar edge
        slab_len = float(2 * reach + rng.uniform(0.04, 0.14))
        slab = _block("slab", "slab", (float(rng.normal(0, 0.003)), 0.0), size=(slab_len, 0.06, 0.02))
        load_kind = str(rng.choice(["cube", "wide", "narrow", "bar"]))
        heavy = float(rng.uniform(1.0, 4.0))  # the load's density over the slab's
        sign = float(rng.choice([-1, 1]))
        ly = float(rng.normal(0, 0.002))
        stack = int(rng.choice([0, 0, 1, 2, 3]))  # blocks stacked on the load
        stack_kinds = [str(rng.choice(["cube", "thin", "narrow"])) for _ in range(stack)]
        stack_dx = np.cumsum(rng.normal(0, 0.006, stack))

        def build(x: float) -> Tower:
            load = _block("load", load_kind, (sign * x, ly))
            load["mass"] *= heavy
            blocks = base + [slab, load]
            for k in range(stack):
                blocks.append(_block(f"s{k}", stack_kinds[k], (sign * x + float(stack_dx[k]), 0.0)))
            return _settled(blocks)  # the pillars stand apart (gap >= 1 cm): nothing is side by side

        target = _target(rng) * 0.05
        tower = _targeted(build, target, 0.0, slab_len / 2)
        x = float(tower.poses[-1 - stack, 0])
        out.append(_row("bridges", f"{pillar} pillars gap={gap * 100:.1f} cm load={load_kind} x{heavy:.1f} at "
                                   f"{x * 100:+.1f} cm +{stack} stacked target={target * 1000:+.1f} mm", tower))
    return out


def levels(count: int, seed: int = 0) -> list[SuiteTower]:
    """Two or three blocks side by side on the table, touching, and a block across their joints moved
    outwards until the static margin is a target."""
    rng = np.random.default_rng([seed, 5])
    out = []
    for i in range(count):
        k = int(rng.choice([2, 3]))
        kind = str(rng.choice(["cube", "narrow", "bar"]))
        w = KINDS[kind][0]
        xs = (np.arange(k) - (k - 1) / 2) * w
        base = [_block(f"base{j}", kind, (float(xs[j]), 0.0)) for j in range(k)]
        top_kind = str(rng.choice(["cube", "bar", "slab", "wide"]))
        ty = float(rng.normal(0, 0.003))
        sign = float(rng.choice([-1, 1]))
        cap = rng.random() < 0.5
        cap_dx = float(rng.normal(0, 0.01))
        beside = np.zeros((k + 2, k + 2), dtype=bool)
        beside[:k, :k] = ~np.eye(k, dtype=bool)

        def build(x: float) -> Tower:
            blocks = base + [_block("top", top_kind, (sign * x, ty))]
            if cap:
                blocks.append(_block("cap", "cube", (sign * x + cap_dx, 0.0)))
            n = len(blocks)
            return _settled(blocks, beside[:n, :n])

        target = _target(rng) * 0.05
        span = (k * w) / 2 + KINDS[top_kind][0] / 2
        tower = _targeted(build, target, 0.0, span * 0.98)
        tx = float(tower.poses[k, 0])
        out.append(_row("levels", f"{k} x {kind} + {top_kind} at {tx * 100:+.1f} cm target={target * 1000:+.1f} mm",
                        tower))
    return out


_SIDE = math.sin(math.pi / 4)
LIES = {  # a bar or slab on its side (about x) or on its end (about y)
    "flat": (0.0, 0.0, 0.0, 1.0),
    "side": (_SIDE, 0.0, 0.0, _SIDE),
    "end": (0.0, _SIDE, 0.0, _SIDE),
}


def sides(count: int, seed: int = 0) -> list[SuiteTower]:
    rng = np.random.default_rng([seed, 6])
    out = []
    for i in range(count):
        n = int(rng.integers(2, 7))
        kinds = [str(rng.choice(["bar", "slab", "cube"])) for _ in range(n)]
        lies = [LIES[str(rng.choice(["flat", "side", "end"]))] if k != "cube" else LIES["flat"] for k in kinds]
        target = _target(rng)
        t = _scaled_column(kinds, rng, target, lies=lies)
        out.append(_row("sides", f"n={n} {'/'.join(kinds)} target={target:+.3f}", t))
    return out


def frictions(count: int, seed: int = 0) -> list[SuiteTower]:
    rng = np.random.default_rng([seed, 7])
    out = []
    for i in range(count):
        n = int(rng.integers(2, 9))
        mu = [float(v) for v in rng.uniform(0.15, 1.0, n)]
        target = _target(rng)
        t = _scaled_column(_kinds(rng, n, i % 2 == 1), rng, target, frictions=mu)
        out.append(_row("frictions", f"n={n} mu {min(mu):.2f}-{max(mu):.2f} target={target:+.3f}", t))
    return out


SUITES: dict[str, Callable[[int, int], list[SuiteTower]]] = {
    "columns": columns,
    "yawed": yawed,
    "tilted": tilted,
    "bridges": bridges,
    "levels": levels,
    "sides": sides,
    "frictions": frictions,
}


def build(sizes: dict[str, int], seed: int = 0) -> list[SuiteTower]:
    """Every suite of ``sizes`` (name -> count; for ``tilted``, towers per tilt), in a fixed order."""
    rows: list[SuiteTower] = []
    for name, make in SUITES.items():
        if sizes.get(name):
            rows.extend(make(sizes[name], seed))
    return rows
