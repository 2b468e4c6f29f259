"""The structural causal model of one episode: exogenous draws -> world poses under interventions.

Pure functions over arrays: no jobs, no outcomes. :class:`Model` turns sample
indices into the initial poses of a world: the factual one, or one with a single
explanation variable at a given deviation from its contrast value. The contrast
worlds, exactly (docs/explain.md has the same table):

- ``actuation``: Wa = 0, the block released exactly at the command.
- ``sensor`` (total effect of misperception): the belief equals the truth, so
  the command, kept relative to the perceived supporting block, moves with that
  block onto where it truly is; the tower is the true one.
- ``perception:<k>`` (block k misperceived): block k where the robot saw it,
  every other block where it truly was, the command unchanged (the belief is
  unchanged; only the world differs in block k).
- ``action``: the command moved to the centre of the perceived top face of the
  supporting block (yaw kept); the tower is the true one.
- ``block:<k>`` (structure) for a block resting on blocks: block k centred in x, y
  over its true supports, orientation kept, and *its load comes along*: every
  block it supports, directly or through others, moves by the same shift, and so
  does the release when the placed block lands on one of them. No contrast world
  takes a block out from under its load.
- physical parameters, where the tower (or the placed block) sets uncertainty: ``mass:<k>``,
  ``friction:<k>`` (block k's, log-normal prior), ``com:<k>`` (its centre of mass in its own frame) and
  ``table-friction``: the contrast value is the prior's nominal (the file's mass or friction, the geometric
  centre, the table's coefficient), every pose and every other draw unchanged. The deviation of a mass or
  friction is its log ratio to the nominal (in column 0: scaling it scales the ratio geometrically); of a
  centre of mass, its offset (x, y, z in the block's frame, metres).
"""

from __future__ import annotations

import numpy as np

from stackcause import geometry
from stackcause.noise import PhysicalPrior, perturb_poses
from stackcause.physics import BlockBody, RolloutParameters, Scene
from stackcause.tower import Tower

from ..episodes import Episode
from .abduction import ExogenousDraws


def supports_of(tower: Tower) -> list[list[int]]:
    """For each block, the blocks it rests on (empty: the table)."""
    sizes, poses = tower.sizes, tower.poses
    hz = geometry.half_height(sizes, poses[:, 3:7])
    axes = geometry.footprint_axes(sizes, poses[:, 3:7])
    bottom, top = poses[:, 2] - hz, poses[:, 2] + hz
    out: list[list[int]] = []
    for i in range(tower.n_blocks):
        under = []
        for j in range(i):
            depth = float(geometry.footprint_overlap_depth(poses[i, :2], axes[i], poses[j, :2], axes[j]))
            if depth > geometry.OVERLAP_EPS_M and abs(top[j] - bottom[i]) < 3e-3:
                under.append(j)
        out.append(under)
    return out


def support_block(tower: Tower, xy: tuple[float, float]) -> int:
    """The block the command is placed on: the highest one whose footprint contains it (else the topmost)."""
    axes = geometry.footprint_axes(tower.sizes, tower.poses[:, 3:7])
    corners = geometry.footprint_corners(tower.poses[:, :2], axes)
    hz = geometry.half_height(tower.sizes, tower.poses[:, 3:7])
    tops = tower.poses[:, 2] + hz
    best, best_top = int(np.argmax(tops)), -np.inf
    for i in range(tower.n_blocks):
        if geometry.signed_distance_inside(np.array(xy), corners[i]) >= 0 and tops[i] > best_top:
            best, best_top = i, tops[i]
    return best


def loads_of(supports: list[list[int]]) -> list[list[int]]:
    """For each block, every block it carries, directly or through others (its load), in index order."""
    n = len(supports)
    out: list[set[int]] = [set() for _ in range(n)]
    for i in range(n - 1, -1, -1):  # supports have lower indices: a block's load is complete before its supports'
        for j in supports[i]:
            out[j] |= {i} | out[i]
    return [sorted(s) for s in out]


PHYSICAL_KINDS = ("mass", "friction", "com")
TABLE_FRICTION = "table-friction"


def physical_prior(ep: Episode) -> PhysicalPrior:
    """The prior over the world's physical parameters: the tower's blocks, then the placed block, and the table."""
    tower = ep.tower
    return PhysicalPrior(tuple(b.uncertainty for b in tower.blocks) + (ep.block.uncertainty,), tower.table_friction,
                         tower.table_friction_rel_sigma)


def physical_variables(ep: Episode) -> dict[str, tuple[str, int | None]]:
    """The physical explanation variables the episode's prior makes uncertain: name -> (kind, body index)."""
    out: dict[str, tuple[str, int | None]] = {}
    bodies = list(ep.tower.blocks) + [ep.block]
    for i, b in enumerate(bodies):
        u = b.uncertainty
        for kind, sigma in (("mass", u.mass_rel_sigma), ("friction", u.friction_rel_sigma), ("com", u.com_sigma_m)):
            if sigma > 0:
                out[f"{kind}:{b.name}"] = (kind, i)
    if ep.tower.table_friction is not None and ep.tower.table_friction_rel_sigma > 0:
        out[TABLE_FRICTION] = ("table", None)
    return out


def variable_names(ep: Episode) -> list[str]:
    """The explanation variables of an episode, in the order the answer lists them before ranking."""
    names = ["actuation", "sensor", "action"]
    if not ep.sensor_noise.is_zero:
        names += [f"perception:{b.name}" for b in ep.tower.blocks]
    for i, under in enumerate(supports_of(ep.tower)):
        if under:
            names.append(f"block:{ep.tower.blocks[i].name}")
    return names + list(physical_variables(ep))


class Model:
    """The SCM of one episode: exogenous draws by sample index, and world poses under interventions.

    A variable's *deviation* is its value relative to its contrast value, an
    ``(N, 3)`` array of (dx, dy, dyaw): the actuation noise; the misperception
    of the supporting block (``sensor``) or of block k (``perception:<k>``),
    truth minus belief; the command minus the centred command; a block's offset
    from centred over its supports.
    """

    def __init__(self, ep: Episode, seed: int):
        self.ep = ep
        self.seed = seed
        tower = ep.tower
        self.n = tower.n_blocks
        self.z0 = tower.poses
        self.names = [b.name for b in tower.blocks]
        self.sizes = np.vstack([tower.sizes, np.array(ep.block.size_m)[None]])
        self.scene = Scene(tower.scene.bodies + (BlockBody(ep.block.name, ep.block.size_m, ep.block.mass_kg, ep.block.friction),))
        self.command = np.array(ep.action, dtype=float)
        self.support = support_block(tower, ep.action[:2])
        self.centred = np.array([self.z0[self.support, 0], self.z0[self.support, 1], ep.action[2]])
        self.supports = supports_of(tower)
        self.loads = loads_of(self.supports)
        self.block_vars = {f"block:{tower.blocks[i].name}": i for i, u in enumerate(self.supports) if u}
        self.perception_vars = {f"perception:{b.name}": i for i, b in enumerate(tower.blocks)}
        self.physical_vars = physical_variables(ep)
        self.prior = physical_prior(ep)
        self.nominal_masses = np.array([b.mass_kg for b in self.scene.bodies])
        self.nominal_frictions = np.array([b.friction for b in self.scene.bodies])
        self.draws = ExogenousDraws(ep, seed)

    # physical parameters

    def parameters(self, g: np.ndarray, var: str | None = None, value: np.ndarray | None = None,
                   bodies: int | None = None) -> RolloutParameters | None:
        """The physical parameters of samples ``g`` (their own streams, mass / friction / com / table-friction
        at index g), with physical variable ``var`` set to deviation ``value`` (N, 3) from its nominal; None when
        the episode sets no uncertainty. ``bodies``: the first so many bodies (the tower alone: n)."""
        if self.prior.is_zero:
            return None
        g = np.asarray(g)
        p = self.prior.draw(self.seed, g, self.nominal_masses, self.nominal_frictions, self.sizes)
        fields = {f: getattr(p, f) for f in RolloutParameters.FIELDS}
        if var in self.physical_vars:
            kind, i = self.physical_vars[var]
            assert value is not None
            N = len(g)
            if kind == "table":
                fields["table_friction"] = self.prior.table_friction * np.exp(value[:, 0])
            elif kind == "com":
                com = fields["com_offset_m"]
                com = np.zeros((N, len(self.nominal_masses), 3)) if com is None else com.copy()
                com[:, i] = value
                fields["com_offset_m"] = com
            else:
                name, nominal = ("mass_kg", self.nominal_masses) if kind == "mass" else ("friction", self.nominal_frictions)
                arr = fields[name]
                arr = np.broadcast_to(nominal, (N, len(nominal))).copy() if arr is None else arr.copy()
                arr[:, i] = nominal[i] * np.exp(value[:, 0])
                fields[name] = arr
        if bodies is not None:
            fields = {k: (v[:, :bodies] if v is not None and k != "table_friction" else v) for k, v in fields.items()}
        return RolloutParameters(**fields)

    def physical_deviation(self, var: str, g: np.ndarray) -> np.ndarray:
        """(N, 3): the drawn value of physical variable ``var`` relative to its nominal (module docstring)."""
        kind, i = self.physical_vars[var]
        p = self.prior.draw(self.seed, np.asarray(g), self.nominal_masses, self.nominal_frictions, self.sizes)
        dev = np.zeros((len(g), 3))
        if kind == "table":
            dev[:, 0] = np.log(p.table_friction / self.prior.table_friction)
        elif kind == "com":
            dev[:] = p.com_offset_m[:, i]
        elif kind == "mass":
            dev[:, 0] = np.log(p.mass_kg[:, i] / self.nominal_masses[i])
        else:
            dev[:, 0] = np.log(p.friction[:, i] / self.nominal_frictions[i])
        return dev

    # exogenous draws

    def sensor_offsets(self, g: np.ndarray) -> np.ndarray:
        """(N, n, 3): true state minus observation, S0 = z0 + Ws offsets."""
        return self.draws.sensor_offsets(g)

    def actuation(self, g: np.ndarray, posterior: bool) -> np.ndarray:
        """(N, 3) actuation noise; from its posterior given the logged release for the episode's samples."""
        return self.draws.actuation(g, posterior)

    # deviations (abducted values relative to nominal)

    def deviation(self, var: str, ws: np.ndarray, wa: np.ndarray) -> np.ndarray:
        N = ws.shape[0]
        if var == "actuation":
            return wa.copy()
        if var in ("sensor", "sensor_redecided"):
            return ws[:, self.support, :].copy()
        if var == "action":
            return np.broadcast_to(self.command - self.centred, (N, 3)).copy()
        if var in self.perception_vars:
            return ws[:, self.perception_vars[var], :].copy()
        i = self.block_vars[var]
        truth = self.z0[None, :, :2] + ws[..., :2]
        dev = np.zeros((N, 3))
        dev[:, :2] = truth[:, i] - truth[:, self.supports[i]].mean(axis=1)
        return dev

    def trivial(self, var: str) -> bool:
        """True when the variable sits at its contrast value in every sample: Y_x' = Y_x exactly."""
        if var == "actuation":
            return self.draws.actuation_pinned_at_zero
        if var in ("sensor", "sensor_redecided") or var in self.perception_vars:
            return self.ep.sensor_noise.is_zero
        if var == "action":
            return not np.any(self.command - self.centred)
        return False  # a block's offset; a physical variable (listed only when its prior is uncertain)

    # worlds

    def poses(self, g: np.ndarray, *, posterior: bool, var: str | None = None, value: np.ndarray | None = None,
              action: np.ndarray | None = None, commands: np.ndarray | None = None) -> np.ndarray:
        """Initial poses ``(N, n + 1, 7)`` of the worlds of samples ``g``, with ``var`` set to deviation ``value``.

        ``action`` replaces the command in every world; ``commands`` ``(N, 3)`` gives each world its own
        command, executed as given on the true tower (the robot decided again: no re-planning)."""
        g = np.asarray(g)
        ws = self.sensor_offsets(g)
        wa = self.actuation(g, posterior)
        N = len(g)
        command = np.broadcast_to(self.command if action is None else action, (N, 3)).copy()
        misperception = ws[:, self.support, :].copy()  # of the support: what the command is kept relative to
        shift = np.zeros((N, 2))  # a structural contrast's shift of the support's load (the release comes along)
        if var == "actuation":
            wa = value
        elif var == "action":
            command = self.centred[None] + value
        elif var == "sensor":
            misperception = value
        elif var in self.perception_vars:
            # Block k's truth is set; the belief (and so the command) is not.
            k = self.perception_vars[var]
            ws = ws.copy()
            ws[:, k, :] = value
            misperception = ws[:, self.support, :].copy()
        truth = perturb_poses(np.broadcast_to(self.z0, (N,) + self.z0.shape), ws)
        if var in self.block_vars:
            i = self.block_vars[var]
            centred = truth[:, self.supports[i], :2].mean(axis=1) + value[:, :2]
            delta = centred - truth[:, i, :2]
            moved = [i] + self.loads[i]
            truth[:, moved, :2] += delta[:, None, :]
            if self.support in moved:
                shift = delta
        if commands is not None:
            command = np.asarray(commands, dtype=float).copy()
        else:
            # Re-plan: the command is kept relative to the perceived support; the belief
            # of the support is truth minus misperception (= z0 in the factual world).
            belief_shift = ws[:, self.support, :] - misperception
            rel = command[:, :2] - self.z0[self.support, :2][None]
            c, s = np.cos(belief_shift[:, 2]), np.sin(belief_shift[:, 2])
            command[:, 0] = self.z0[self.support, 0] + belief_shift[:, 0] + c * rel[:, 0] - s * rel[:, 1]
            command[:, 1] = self.z0[self.support, 1] + belief_shift[:, 1] + s * rel[:, 0] + c * rel[:, 1]
            command[:, 2] += belief_shift[:, 2]
        placed = np.zeros((N, 1, 7))
        placed[:, 0, 0] = command[:, 0] + wa[:, 0] + shift[:, 0]
        placed[:, 0, 1] = command[:, 1] + wa[:, 1] + shift[:, 1]
        placed[:, 0, 3:7] = geometry.yaw_quat(command[:, 2] + wa[:, 2])
        world = geometry.settle_heights(self.sizes, np.concatenate([truth, placed], axis=1))
        # A release that misses the tower drops from the height of its support's top, as it would.
        hz = geometry.half_height(self.sizes, world[..., 3:7])
        support_top = world[:, self.support, 2] + hz[:, self.support]
        world[:, -1, 2] = np.maximum(world[:, -1, 2], support_top + hz[:, -1])
        return world

    def true_towers(self, g: np.ndarray) -> np.ndarray:
        """``(N, n, 7)``: the true tower S0 of samples ``g`` (not settled)."""
        g = np.asarray(g)
        return perturb_poses(np.broadcast_to(self.z0, (len(g),) + self.z0.shape), self.sensor_offsets(g))

    def tower_poses(self, g: np.ndarray) -> np.ndarray:
        """``(N, n, 7)``: the true tower S0 of samples ``g`` alone, before the placement (settled)."""
        return geometry.settle_heights(self.sizes[: self.n], self.true_towers(g))

    def deviations(self, var: str, g: np.ndarray, posterior: bool) -> np.ndarray:
        g = np.asarray(g)
        if var in self.physical_vars:
            return self.physical_deviation(var, g)
        return self.deviation(var, self.sensor_offsets(g), self.actuation(g, posterior))

    def support_face(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The perceived support's top face: centre (2,), unit axes (2, 2) and half-extents (2,)."""
        tower = self.ep.tower
        axes = geometry.footprint_axes(tower.sizes[self.support], tower.poses[self.support, 3:7])
        half = np.linalg.norm(axes, axis=-1)
        return tower.poses[self.support, :2].copy(), axes / half[:, None], half

    def grid(self, points: int) -> list[np.ndarray]:
        """The command, then ``points`` x ``points`` commands over the whole perceived top face of the support
        (cell centres in the support's frame, yaw kept), for the contrastive search over actions."""
        if points <= 0:
            return []
        centre, unit, half = self.support_face()
        steps = -1.0 + (2.0 * np.arange(points) + 1.0) / points
        out = [self.command.copy()]
        for b in steps:
            for a in steps:
                xy = centre + a * half[0] * unit[0] + b * half[1] * unit[1]
                if np.hypot(*(xy - self.command[:2])) < 1e-9:
                    continue
                out.append(np.array([xy[0], xy[1], self.command[2]]))
        return out
