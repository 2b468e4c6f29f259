"""Episodes with a known cause: the true world built first, checked in both engines, then logged as seen.

    python -m bench.planted --count 200 [--seed 0] [--out planted.jsonl]

Each episode starts from a tower as the robot saw it (a column of 5 cm cubes,
1 to 3 of them, small seen offsets) and plants one cause in the *true* world:

- ``release``: the block slipped on release, by enough to topple it (sizes and
  directions vary); the release is not logged, or logged with a 1 mm sigma.
- ``perception``: block k (any level, the bottom one included) truly sat away
  from where it was seen (the blocks above it were seen correctly, so they are
  truly where they were seen); the release is logged exactly, or not logged.
- ``action``: the command itself was off-centre far enough to fall with exact
  perception and release (on straight and on leaning towers).
- ``stood``: a tower that stood; no single variable was necessary (the expected
  headline is none).

The placed block is light (30 g), ordinary (100 g) or heavy (400 g).

Every true world (and the world with the planted cause removed, which must have
the opposite outcome) is simulated in both engines through their plugins; an
episode is kept only if both engines agree with the planted story. The episode
file is then what the robot saw and logged: the seen tower, the noise priors, the
command, the outcome and, where logged, the release pose.

**Identifiable or not.** A planted cause is the best answer only if the evidence
favours it: under the episode's Gaussian noise priors, the planted deviation
costs ``z_p`` standard deviations; every competitor (a release slip when the
release is not logged exactly, a misperception of each other block) is searched
for the smallest deviation ``z_c`` (over 16 directions, by bisection, with the
static centre-of-mass oracle) that, with the planted cause removed, reproduces
the outcome with the tower standing on its own. The episode is *identifiable*
when the planted cause is more likely by a clear margin: ``z_c^2 - z_p^2 >=
IDENTIFIABLE_MARGIN`` for every competitor (a likelihood ratio of at least e).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stackcause import geometry
from stackcause.equilibrium import tree_margins_batch
from stackcause.physics import BlockBody, Scene, SimSettings

CUBE = 0.05
HALF = CUBE / 2
TOWER_MASS = 0.1
PLACED_MASSES = (0.03, 0.1, 0.4)
CAUSES = ("release", "perception", "action", "stood")
IDENTIFIABLE_MARGIN = 2.0
DIRECTIONS = 16
ENGINES = ("mujoco", "pybullet")


@dataclass
class Planted:
    """One planted episode: the episode file (as seen), the truth behind it and the expected answer."""

    name: str
    cause: str  # release | perception | action | stood
    episode: dict[str, Any]
    expected: list[str | None]  # top causes that are right (None: no single variable was necessary)
    level: int | None = None  # perception: the misperceived block's level
    magnitude_m: float = 0.0  # the planted deviation
    z_planted: float = 0.0  # in standard deviations of its noise prior (0 for a command)
    z_competitor: float = math.inf  # the best competitor's
    competitor: str | None = None
    identifiable: bool = True
    engines: dict[str, dict[str, bool]] = field(default_factory=dict)  # engine -> {"truth_fell", "removed_fell"}

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ("name", "cause", "episode", "expected", "level", "magnitude_m",
                                               "z_planted", "z_competitor", "competitor", "identifiable", "engines")}


# --- worlds ---------------------------------------------------------------------------


def world_poses(seen_x: np.ndarray, seen_y: np.ndarray, offsets: np.ndarray, release_xy: np.ndarray) -> np.ndarray:
    """``(R, n + 1, 7)``: the towers at seen + offsets (R, n, 2) and the placed block released at release_xy (R, 2),
    settled onto their supports."""
    r, n = offsets.shape[:2]
    poses = np.zeros((r, n + 1, 7))
    poses[:, :n, 0] = seen_x[None] + offsets[..., 0]
    poses[:, :n, 1] = seen_y[None] + offsets[..., 1]
    poses[:, n, :2] = release_xy
    poses[..., 6] = 1.0
    sizes = np.full((n + 1, 3), CUBE)
    return geometry.settle_heights(sizes, poses)


def oracle_fell(poses: np.ndarray, masses: np.ndarray) -> np.ndarray:
    """The centre-of-mass rule: (R,) True where the state falls (no tree: counted as fallen)."""
    sizes = np.full((poses.shape[1], 3), CUBE)
    m = tree_margins_batch(sizes, masses, poses)
    return ~(m.tree & (m.margin_m >= 0))


def scene(n: int, placed_mass: float) -> Scene:
    bodies = tuple(BlockBody(f"b{k}", (CUBE,) * 3, TOWER_MASS, 0.5) for k in range(n))
    return Scene(bodies + (BlockBody("placed", (CUBE,) * 3, placed_mass, 0.5),))


def _unit(theta: float) -> np.ndarray:
    return np.array([math.cos(theta), math.sin(theta)])


def _min_flip(build, masses: np.ndarray, want_fell: bool, tower_masses: np.ndarray, hi: float = 0.06) -> float:
    """Smallest magnitude m (over DIRECTIONS directions) at which ``build(m, dir)`` -> (tower, world) poses gives
    ``want_fell`` for the world while the tower alone stands; inf if none up to ``hi``."""
    best = math.inf
    for d in range(DIRECTIONS):
        u = _unit(2 * math.pi * d / DIRECTIONS)
        grid = np.linspace(0.0, hi, 121)[1:]
        tower, world = build(grid, u)
        ok = (oracle_fell(world, masses) == want_fell) & ~oracle_fell(tower, tower_masses)
        if ok.any():
            best = min(best, float(grid[np.argmax(ok)]))
    return best


# --- the generator ---------------------------------------------------------------------------


def generate(count: int, seed: int = 0, engines: tuple[str, ...] = ENGINES, log=None) -> list[Planted]:
    """``count`` planted episodes, cause types in turn, each checked in ``engines``."""
    from stackcause.backends import create_backend

    rng = np.random.default_rng(seed)
    backends = {name: create_backend(name) for name in engines}
    settings = SimSettings()
    out: list[Planted] = []
    tries = 0
    try:
        while len(out) < count:
            tries += 1
            if tries > 20 * count + 100:
                raise RuntimeError(f"only {len(out)} of {count} episodes after {tries} tries")
            cause = CAUSES[len(out) % len(CAUSES)]
            p = _draw(cause, rng, f"{cause}-{len(out):03d}")
            if p is None or not _check(p, backends, settings):
                continue
            _label(p)
            out.append(p)
            if log is not None:
                log(f"{p.name}: {p.cause} level={p.level} {p.magnitude_m * 100:.1f} cm z={p.z_planted:.1f} "
                    f"competitor={p.competitor} z={p.z_competitor:.1f} identifiable={p.identifiable}")
    finally:
        for be in backends.values():
            be.close()
    return out


def _draw(cause: str, rng: np.random.Generator, name: str) -> Planted | None:
    n = int(rng.integers(1, 4))
    lean = rng.random() < 0.3
    steps = rng.uniform(-0.004, 0.004, size=n)
    if lean and n > 1:
        steps[1:] = rng.choice([-1, 1]) * rng.uniform(0.006, 0.010)
    steps[0] = 0.0
    seen_x = np.cumsum(steps)
    seen_y = np.zeros(n)
    # Noise priors as the robot's own calibration would state them: a sloppy gripper where slips are planted,
    # a poor camera where misperceptions are (so the planted deviation is a plausible one, 1.5 - 3.5 sigma).
    sigma_s = float(rng.choice([0.005, 0.008] if cause == "perception" else [0.002, 0.003]))
    sigma_a = float(rng.choice([0.008, 0.012] if cause == "release" else [0.003, 0.004]))
    placed_mass = float(rng.choice(PLACED_MASSES))
    masses = np.r_[np.full(n, TOWER_MASS), placed_mass]
    top = np.array([seen_x[-1], 0.0])
    zero = np.zeros((1, n, 2))
    command = top + rng.uniform(-0.003, 0.003, size=2)
    release_log: dict[str, Any] | None = None
    truth_offsets = np.zeros((n, 2))
    truth_release = command.copy()
    removed_offsets, removed_release = zero[0], command
    expected: list[str | None]
    level, magnitude, z_p = None, 0.0, 0.0
    theta = float(rng.uniform(0, 2 * math.pi))
    u = _unit(theta)
    if cause == "release":
        need = _first_fall(lambda m: world_poses(seen_x, seen_y, np.zeros((len(m), n, 2)), command[None] + m[:, None] * u),
                           masses)
        if need is None:
            return None
        magnitude = need + float(rng.uniform(0.002, 0.012))
        if magnitude > 3.5 * sigma_a:
            return None
        truth_release = command + magnitude * u
        z_p = magnitude / sigma_a
        if rng.random() < 0.33:
            release_log = {"x": float(truth_release[0]), "y": float(truth_release[1]), "yaw": 0.0, "sigma_m": 0.001}
        expected = ["actuation"]
    elif cause == "perception":
        level = int(rng.integers(0, n))
        command = top + float(rng.uniform(0.0, 0.016)) * _unit(float(rng.uniform(0, 2 * math.pi)))

        def shifted(m: np.ndarray, u: np.ndarray) -> np.ndarray:
            off = np.zeros((len(m), n, 2))
            off[:, level] = m[:, None] * u
            return world_poses(seen_x, seen_y, off, np.broadcast_to(command, (len(m), 2)))

        # A direction in which the smallest toppling misperception is plausible (1.5 - 3.2 sigma): rarer ones leave
        # (almost) no consistent samples at the bench's sample counts.
        options = []
        for d in range(DIRECTIONS):
            ud = _unit(2 * math.pi * d / DIRECTIONS + float(rng.uniform(0, 2 * math.pi / DIRECTIONS)))
            nd = _first_fall(lambda m, ud=ud: shifted(m, ud), masses)
            if nd is not None and 1.5 * sigma_s <= nd <= 3.2 * sigma_s:
                options.append((nd, ud))
        if not options:
            return None
        need, u = options[int(rng.integers(len(options)))]
        magnitude = need + float(rng.uniform(0.0005, 0.002))
        truth_offsets[level] = magnitude * u
        z_p = magnitude / sigma_s
        # The tower alone (before the placement) must have stood with the block where it truly was.
        tower_alone = world_poses(seen_x, seen_y, truth_offsets[None], command[None])[:, :n]
        if oracle_fell(tower_alone, masses[:n])[0]:
            return None
        if rng.random() < 0.67:
            release_log = {"x": float(command[0]), "y": float(command[1]), "yaw": 0.0, "sigma_m": 0.0}
        expected = [f"perception:b{level}"] + (["sensor"] if level == n - 1 else [])
    elif cause == "action":
        need = _first_fall(lambda m: world_poses(seen_x, seen_y, np.zeros((len(m), n, 2)), top[None] + m[:, None] * u),
                           masses)
        if need is None:
            return None
        magnitude = need + float(rng.uniform(0.001, 0.008))
        command = top + magnitude * u
        truth_release = command.copy()
        removed_release = top
        release_log = {"x": float(command[0]), "y": float(command[1]), "yaw": 0.0, "sigma_m": 0.0} \
            if rng.random() < 0.5 else None
        expected = ["action"]
    else:  # stood
        command = top + rng.uniform(-0.004, 0.004, size=2)
        truth_release = command + rng.normal(0, sigma_a / 2, size=2)
        truth_offsets = rng.normal(0, sigma_s / 2, size=(n, 2))
        removed_offsets, removed_release = zero[0], top
        expected = [None]
    ep = {
        "name": name,
        "tower": {"blocks": [{"name": f"b{k}", "size": [CUBE] * 3, "mass": TOWER_MASS,
                              "position": [float(seen_x[k]), float(seen_y[k]), HALF + k * CUBE]} for k in range(n)]},
        "sensor_noise": {"sigma_x_m": sigma_s, "sigma_y_m": sigma_s},
        "actuation_noise": {"sigma_x_m": sigma_a, "sigma_y_m": sigma_a},
        "block": {"name": "placed", "size": [CUBE] * 3, "mass": placed_mass, "friction": 0.5},
        "action": {"x": float(command[0]), "y": float(command[1]), "yaw": 0.0},
        "outcome": "stood" if cause == "stood" else "fell",
    }
    if release_log is not None:
        ep["evidence"] = {"release_pose": release_log}
    p = Planted(name, cause, ep, expected, level, magnitude, z_p)
    p._truth = (seen_x, seen_y, truth_offsets, truth_release, removed_offsets, removed_release, masses,  # type: ignore[attr-defined]
                sigma_s, sigma_a, command)
    return p


def _first_fall(build, masses: np.ndarray, hi: float = 0.05) -> float | None:
    grid = np.linspace(0.0, hi, 201)[1:]
    fell = oracle_fell(build(grid), masses)
    return float(grid[np.argmax(fell)]) if fell.any() else None


def _check(p: Planted, backends: dict[str, Any], settings: SimSettings) -> bool:
    """Both engines agree: the true world has the episode's outcome, the world without the planted cause the other
    (for a tower that stood: it stood, and so did the seen tower with the command)."""
    seen_x, seen_y, off, rel, off0, rel0, masses, *_ = p._truth  # type: ignore[attr-defined]
    n = len(seen_x)
    worlds = np.concatenate([world_poses(seen_x, seen_y, off[None], rel[None]),
                             world_poses(seen_x, seen_y, off0[None], np.asarray(rel0)[None])])
    sc = scene(n, float(masses[-1]))
    want = (p.cause != "stood", False)
    for name, be in backends.items():
        out = be.simulate(sc, worlds, settings)
        fell = [bool(v) for v in out.fell]
        p.engines[name] = {"truth_fell": fell[0], "removed_fell": fell[1]}
        if tuple(fell) != want:
            return False
    return True


def _label(p: Planted) -> None:
    """Identifiable or not: the planted deviation against the cheapest competitor, in prior standard deviations."""
    seen_x, seen_y, off, rel, off0, rel0, masses, sigma_s, sigma_a, command = p._truth  # type: ignore[attr-defined]
    n = len(seen_x)
    if p.cause == "stood":
        p.identifiable, p.z_competitor = True, math.inf
        return
    want = True
    tower_masses = masses[:n]
    base_off = off0 if p.cause != "release" else off
    base_rel = np.asarray(rel0 if p.cause == "action" else (command if p.cause == "release" else rel))
    competitors = []
    log = p.episode.get("evidence", {}).get("release_pose")
    if p.cause != "release" and (log is None or log.get("sigma_m", 0) > 0):
        def slip(m: np.ndarray, u: np.ndarray):
            offs = np.broadcast_to(base_off, (len(m), n, 2))
            w = world_poses(seen_x, seen_y, offs, base_rel[None] + m[:, None] * u)
            return w[:, :n], w
        competitors.append(("actuation", slip, sigma_a))
    for k in range(n):
        if p.cause == "perception" and k == p.level:
            continue

        def mis(m: np.ndarray, u: np.ndarray, k=k):
            offs = np.repeat(np.asarray(base_off)[None], len(m), axis=0).copy()
            offs[:, k] += m[:, None] * u
            w = world_poses(seen_x, seen_y, offs, np.broadcast_to(base_rel, (len(m), 2)))
            return w[:, :n], w
        competitors.append((f"perception:b{k}", mis, sigma_s))
    best, which = math.inf, None
    for name, build, sigma in competitors:
        m = _min_flip(build, masses, want, tower_masses)
        z = m / sigma
        if z < best:
            best, which = z, name
    p.z_competitor, p.competitor = best, which
    p.identifiable = best**2 - p.z_planted**2 >= IDENTIFIABLE_MARGIN


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench.planted", description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="write one episode per line (JSON) here")
    args = parser.parse_args(argv)
    episodes = generate(args.count, args.seed, log=lambda s: print(s, file=sys.stderr))
    lines = [json.dumps(p.to_dict()) for p in episodes]
    if args.out:
        args.out.write_text("\n".join(lines) + "\n")
    by = {}
    for p in episodes:
        key = (p.cause, p.identifiable)
        by[key] = by.get(key, 0) + 1
    for (cause, ident), k in sorted(by.items()):
        print(f"{cause:11s} {'identifiable' if ident else 'not identifiable':17s} {k}")
    return 0


if __name__ == "__main__":
    sys.exit(main())


# --- physical causes: a parameter of the world differed from the tower file's nominal ------------------------

PLANK = (0.16, 0.05, 0.02)
PHYSICAL_CAUSES = ("mass", "com")


def _counterweight_tower(cw_mass: float, cw_com_x: float = 0.0) -> tuple[list[dict], float]:
    """A plank overhanging a base cube to +x, held by a counterweight cube ``cw`` on its -x end; the command
    (x) near the plank's +x end. Returns the tower's blocks (as seen, exactly) and the command's x."""
    base = {"name": "base", "size": [CUBE] * 3, "mass": TOWER_MASS, "position": [0.0, 0.0, HALF]}
    plank = {"name": "plank", "size": list(PLANK), "mass": 0.05,
             "position": [0.03, 0.0, CUBE + PLANK[2] / 2]}
    cw = {"name": "cw", "size": [CUBE] * 3, "mass": cw_mass,
          "position": [-0.025, 0.0, CUBE + PLANK[2] + HALF]}
    return [base, plank, cw], 0.085


def physical_episode(cause: str, ratio: float, *, sigma: float = 0.3, name: str | None = None) -> Planted:
    """A planted physical cause (``mass``: the counterweight ``cw`` was ``ratio`` x its nominal 0.2 kg; ``com``:
    its centre of mass sat ``ratio`` x 2 cm towards +x, off its geometric centre), the tower file giving the
    nominal with an uncertainty ``sigma`` (mass: log-normal; com: metres x 0.1). The placed block (0.1 kg, its
    own mass uncertain by 10%) is released at the plank's far end: with the nominal it stands, in the planted
    world it falls. Sensor and actuation noise 1 mm, the release not logged; the table's friction uncertain
    (a distractor)."""
    blocks, x = _counterweight_tower(0.2)
    if cause == "mass":
        blocks[2]["uncertainty"] = {"mass_rel_sigma": sigma}
        truth = {"mass_kg": {"cw": 0.2 * ratio}}
    elif cause == "com":
        blocks[2]["uncertainty"] = {"com_sigma_m": sigma * 0.1}
        truth = {"com_offset_m": {"cw": [0.02 * ratio, 0.0, 0.0]}}
    else:
        raise ValueError(f"unknown physical cause {cause!r} (known: {', '.join(PHYSICAL_CAUSES)})")
    blocks[1]["uncertainty"] = {"friction_rel_sigma": 0.2}
    ep = {"name": name or f"planted-{cause}-{ratio:g}", "tower": {"blocks": blocks, "table": {"friction": 0.5,
                                                                                          "friction_rel_sigma": 0.2}},
          "sensor_noise": {"sigma_x_m": 0.001, "sigma_y_m": 0.001, "sigma_yaw_rad": 0.0},
          "actuation_noise": {"sigma_x_m": 0.001, "sigma_y_m": 0.001, "sigma_yaw_rad": 0.0},
          "block": {"name": "placed", "size": [CUBE] * 3, "mass": 0.1, "uncertainty": {"mass_rel_sigma": 0.1}},
          "action": {"x": x, "y": 0.0, "yaw": 0.0}, "outcome": "fell"}
    return Planted(ep["name"], cause, ep, [f"{cause}:cw"], magnitude_m=ratio,
                   engines={"truth": truth})  # type: ignore[dict-item]


def physical_worlds(p: Planted, engine: Any) -> dict[str, bool]:
    """The planted world and the world with the cause removed (the nominal), exactly as seen otherwise: whether
    each fell on ``engine`` (the planted story needs True, False)."""
    from stackcause.physics import RolloutParameters

    blocks = p.episode["tower"]["blocks"]
    bodies = tuple(BlockBody(b["name"], tuple(b["size"]), b["mass"], 0.5) for b in blocks) + (
        BlockBody("placed", (CUBE,) * 3, 0.1, 0.5),)
    poses = np.zeros((1, len(bodies), 7))
    for i, b in enumerate(blocks):
        poses[0, i, :3] = b["position"]
    poses[0, -1, :3] = [p.episode["action"]["x"], 0.0, CUBE + PLANK[2] + HALF]
    poses[..., 6] = 1.0
    truth = p.engines["truth"]
    nominal = RolloutParameters(mass_kg=np.array([[b.mass_kg for b in bodies]]))
    if "mass_kg" in truth:
        planted = RolloutParameters(mass_kg=np.array([[truth["mass_kg"].get(b.name, b.mass_kg) for b in bodies]]))
    else:
        com = np.zeros((1, len(bodies), 3))
        for i, b in enumerate(bodies):
            com[0, i] = truth["com_offset_m"].get(b.name, [0.0, 0.0, 0.0])
        planted = RolloutParameters(com_offset_m=com)
    settings = SimSettings()
    scene_ = Scene(bodies)
    return {"planted_fell": bool(engine.simulate(scene_, poses, settings, planted).fell[0]),
            "nominal_fell": bool(engine.simulate(scene_, poses, settings, nominal).fell[0])}
