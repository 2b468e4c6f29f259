"""The sequence query's plan: an anytime beam search over block orders and poses, as a pure state machine.

A *node* is a prefix of the sequence: which blocks were placed, in which order, at which candidate poses. Its
per-sample record says, for each sample k of the (standing) belief, whether every step so far stood and, if
so, the engine's final poses: the world the next step is planned in (so later steps are planned over samples
of the outcome, not over the nominal tower). Children of a node are (next block, candidate pose) pairs.

The search is a sequence of *passes* with a growing beam width and sample count ((1, 16), (2, 32), ... up
to the request's ``beam`` and ``samples``). A pass walks the steps depth by depth; at each depth the children
of the beam are compared by *sequential elimination*: every child is rolled out on samples [0, 4), the best
third is kept (at least the beam width), those are rolled out on [0, 8), and so on, doubling to the pass's
sample count, where the beam of the next depth is chosen (the best child of each distinct block order
first, so a free order keeps several orders alive, then the rest by rank). The previous pass's best plan is
always kept in the beam, so a later pass compares its plan with the earlier one on the same samples.

The *incumbent* is the greedy's plan as the search can make it: the blocks in the listed order (in a free order
the first listed of those not ruled out), each at the paper's threshold centroid among the step's candidates
(:meth:`SequencePlan._incumbent_child`, judged on the first look's samples). It is kept in the beam at every
depth, and a pass answers the search's best plan only if that beats the incumbent beyond sampling noise on
the same samples (a paired sign test, :meth:`SequencePlan._answer_plan`); otherwise it answers the incumbent,
so where the look-ahead has no evidence the planner makes the greedy's choice. A search stopped before its
first pass finished answers the incumbent's prefix.

Common random numbers: sample k of every node has the same belief sample and the same noise at each step
(coordinator/sequence/model.py), so children are compared on paired samples, and outcomes are memoised by
(node, sample): a later pass reuses every rollout an earlier one ran.

Rollouts are asked for in *waves* (one elimination round), and nothing is decided until the whole wave is
back, so the answer depends only on the outcomes: not on worker count, arrival order or job size. A wave is
submitted only if it fits in what is left of the rollout budget; otherwise the search ends and the answer is
the best plan of the last finished pass (or, if none finished, the best prefix found, ``complete: false``).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from stackcause import stats
from stackcause.noise import sample_true_states
from stackcause.physics import RolloutOutcomes
from stackcause.stats import sign_test_p

from ..plans import DEFAULT_JOB_ROLLOUTS, RolloutJob, Step
from .model import (
    FIRST_LOOK,
    TARGET_TOLERANCE_M,
    Candidate,
    SequenceRequest,
    can_stack,
    candidates_for,
    commanded,
    drop_block,
    face_half_extents,
    scene_for,
    step_initial_poses,
    tops_of,
    tower_support,
)

KEEP_FRACTION = 1.0 / 3.0  # of the children still in the race, kept at each elimination round
FIRST_PASS_SAMPLES = 16
FIRST_STEP_WIDTH = 2  # the least beam width at the first step, in every pass
TIE_SAMPLES = 2  # children whose values differ by at most this many samples' worth (or 5%) count as tied
INCUMBENT_THRESHOLD = 0.9  # the greedy's per-step threshold (the paper's centroid rule) for the incumbent's poses
DEPART_P = 0.05  # the search's plan replaces the incumbent only if a paired sign test says it is better at this level


def tie_tolerance(n: int) -> float:
    """Values within this of the best are tied for the selection's spread (two samples in n, at least 0.05)."""
    return max(TIE_SAMPLES / max(1, n), 0.05)


def pose_distance(a: "Node", b: "Node") -> float:
    """How far apart two prefixes' poses are: the steps' (u, v) offsets in their supports' frames, compared step
    by step (metres); prefixes of different block orders are as far apart as can be."""
    if a.blocks != b.blocks:
        return math.inf
    return math.sqrt(sum((x.u - y.u) ** 2 + (x.v - y.v) ** 2 + (0.01 * (x.yaw_rel - y.yaw_rel)) ** 2
                         for x, y in zip(_candidates(a), _candidates(b))))


def _candidates(node: "Node") -> list[Candidate]:
    out = []
    while node is not None and node.candidate is not None:
        out.append(node.candidate)
        node = node.parent  # type: ignore[assignment]
    return out


@dataclass(eq=False)
class Node:
    """A prefix of the sequence and what its samples did."""

    key: tuple[tuple[int, int], ...]  # ((block index, candidate index), ...)
    parent: "Node | None"
    candidate: Candidate | None
    sizes: np.ndarray  # (n_t, 3) of the world after this prefix
    support: int  # the block the next step rests on
    nominal: np.ndarray  # (n_t, 7) the tower if every command were executed exactly
    stood: np.ndarray  # (cap,) int8: 1 every step stood, 0 a step fell, -1 not known
    chunks: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (idx, final poses) simulated
    final: np.ndarray | None = None  # (cap, n_t, 7), consolidated when the node becomes a parent
    top: np.ndarray | None = None  # (cap,) top height of each sample's outcome (NaN unknown)
    live: np.ndarray | None = None  # (cap,) bool: in a job not yet back
    dead_end: bool = False  # no remaining block fits on its top

    @property
    def depth(self) -> int:
        return len(self.key)

    @property
    def blocks(self) -> tuple[int, ...]:
        return tuple(b for b, _ in self.key)

    def worlds(self, idx: np.ndarray) -> np.ndarray:
        if self.final is None:
            self.consolidate()
        assert self.final is not None
        return self.final[idx]

    def consolidate(self) -> None:
        if not self.chunks:
            return  # the root (its worlds are the belief samples) or a node with nothing simulated
        cap = len(self.stood)
        final = np.full((cap,) + self.nominal.shape, np.nan)
        for idx, poses in self.chunks:
            final[idx] = poses
        self.final = final


class _OutOfBudget(Exception):
    pass


class SequencePlan:
    """The sequence query (see the module docstring)."""

    kind = "sequence"

    def __init__(self, request: SequenceRequest, job_rollouts: int = DEFAULT_JOB_ROLLOUTS,
                 state_indices: np.ndarray | None = None, clock: Any = time.monotonic,
                 started_at: float | None = None):
        self.request = request
        self.clock = clock  # read only for the request's time_limit_s (a wall-clock stop is not reproducible)
        self._started_at = started_at  # when the query's plan was built (the evidence's time counts), else start()
        self._stop = threading.Event()  # set from any thread (request_stop): answer with the best plan so far
        self.stop_reason: str | None = None
        self.backend = request.backend
        self.job_rollouts = max(1, int(job_rollouts))
        self.cap = request.samples if state_indices is None else min(request.samples, len(state_indices))
        if self.cap < 1:
            raise ValueError("a sequence plan needs at least one sample")
        tower = request.tower
        states = np.arange(self.cap) if state_indices is None else np.asarray(state_indices[: self.cap], dtype=np.int64)
        true_states = sample_true_states(tower.poses, tower.sizes, request.sensor_noise, request.seed, states)
        self.settings = dataclasses.replace(request.settings, record_final_poses=True)
        root = Node((), None, None, tower.sizes, tower_support(tower), tower.poses.copy(),
                    np.ones(self.cap, dtype=np.int8))
        root.final = true_states
        root.top = tops_of(true_states, tower.sizes)
        self.root = root
        self.nodes: dict[tuple, Node] = {(): root}
        self._cands: dict[tuple, list[Candidate]] = {}
        self._extra: dict[tuple, list[Candidate]] = {}  # (parent key, block) -> off-grid candidates (the incumbent's)
        self.passes = self._pass_schedule()
        self.simulated = 0  # outcomes known (simulated or certified): what the budget counts
        self.certified = 0  # of those, certified by the oracle (:meth:`_certify`)
        self.planned = 0
        self.passes_done: list[dict[str, Any]] = []
        self.best: Node | None = None  # of the last finished pass: the plan answered (the incumbent unless departed)
        self.search_best: Node | None = None  # the search's best whole plan of the last finished pass
        self.incumbent: Node | None = None  # the greedy-like plan of the last pass (:meth:`_incumbent_child`)
        self.departure: dict[str, Any] | None = None  # the last pass's paired comparison, search's best vs incumbent
        self.best_partial: Node | None = None  # the best prefix seen, for a budget that ends before any pass
        self.considered: dict[tuple, list[tuple[Node, int]]] = {}  # parent key -> (child, samples at its last look)
        self.exhausted = False
        self.ruled_out: dict[tuple, set[int]] = {}  # parent key -> blocks after which the rest cannot be stacked
        self._partial_look = 0
        self._jobs: dict[int, list[tuple[tuple, np.ndarray]]] = {}
        self._next_key = 0
        self._search = self._run()
        self._answer: dict[str, Any] | None = None

    # -- the protocol -------------------------------------------------------------------

    def start(self) -> Step:
        if self._started_at is None:
            self._started_at = self.clock()
        return self._advance()

    def request_stop(self, reason: str = "cancelled") -> bool:
        """Ask the search to stop and answer with its best plan so far, marked partial (thread-safe: it only sets
        a flag; the plan answers at the next result it is fed, or, if it has no plan yet, as soon as its first
        elimination round is in). False if the plan has already answered."""
        if self._answer is not None:
            return False
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stop.set()
        return True

    def _stopping(self) -> bool:
        """Stop now: asked to (``request_stop``) or past the request's time limit, and there is a plan to give."""
        if self._answer is not None or (self.best is None and self.best_partial is None):
            return False
        if self._stop.is_set():
            return True
        limit = self.request.time_limit_s
        if limit is not None and self._started_at is not None and self.clock() - self._started_at >= limit:
            self.stop_reason = self.stop_reason or "time_limit"
            return True
        return False

    def _stop_now(self) -> Step:
        """The best plan so far as the answer; the jobs still out are no longer needed."""
        from .presentation import sequence_answer

        outstanding = sorted(self._jobs)
        self._jobs.clear()
        self._search.close()
        self._answer = sequence_answer(self, stopped=True)
        return Step(cancel=outstanding, answer=self._answer)

    def on_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> Step:
        segments = self._jobs.pop(job.key, None)
        if segments is None:
            return Step()  # a duplicate, or a job still out when the search stopped
        row = 0
        for key, idx in segments:
            node = self.nodes[key]
            m = len(idx)
            node.stood[idx] = np.where(outcomes.fell[row:row + m], 0, 1)
            assert outcomes.final_poses is not None, "sequence jobs record final poses"
            poses = outcomes.final_poses[row:row + m]
            node.chunks.append((idx, poses))
            assert node.top is not None and node.live is not None
            node.top[idx] = tops_of(poses, node.sizes)
            node.live[idx] = False
            row += m
        self.simulated += row
        if self._stopping():
            return self._stop_now()
        if self._jobs:
            return Step()
        return self._advance()

    def progress(self) -> tuple[int, int]:
        return self.simulated, max(self.planned, self.simulated)

    def _advance(self) -> Step:
        """Run the search to its next wave (or its end)."""
        if self._stopping():
            return self._stop_now()
        while True:
            try:
                wave = next(self._search)
            except StopIteration:
                from .presentation import sequence_answer

                self._answer = sequence_answer(self)
                return Step(answer=self._answer)
            if self._stopping():  # asked to stop before the first plan was known: the first one is given
                return self._stop_now()
            wave = self._certify(wave)
            if wave:
                return Step(jobs=self._pack(wave))
            # every outcome of the wave was certified: on to the next

    def _certify(self, wave: list[tuple[tuple, np.ndarray]]) -> list[tuple[tuple, np.ndarray]]:
        """Settle the wave's outcomes the static-equilibrium oracle decides (coordinator/certify.py) and return
        the rest, to simulate. Certified: a clear fall at any step (a fallen sample's poses are never used: it
        stays fallen for every later step), and a clear stand at a plan's last step when only standing counts
        (objective ``complete``: no later step is planned on its poses; its height is taken at rest where it was
        released, which is where a block in static equilibrium stays). A stand before the last step is always
        simulated: the next step is planned on the engine's outcome pose, which the oracle does not give.
        Certified outcomes count against the budget as simulated ones do; ``physics_only`` turns this off."""
        if self.request.physics_only:
            return wave
        from ..certify import certify

        rest = []
        for key, idx in wave:
            node = self.nodes[key]
            poses = self._initial(key, idx)
            job = RolloutJob(-1, scene_for(self.request.tower, [self.request.blocks[b] for b in node.blocks]),
                             poses, self.settings)
            verdict, _ = certify(job)
            if not (self.request.objective == "complete" and node.depth >= self.request.steps):
                verdict[verdict == 1] = -1
            done = verdict >= 0
            if done.any():
                rows = idx[done]
                node.stood[rows] = verdict[done]
                assert node.top is not None
                stood = verdict[done] == 1
                node.top[rows] = np.where(stood, tops_of(poses[done], node.sizes), np.nan)
                node.chunks.append((rows, np.where(stood[:, None, None], poses[done], np.nan)))
                self.simulated += int(done.sum())
                self.certified += int(done.sum())
            if (~done).any():
                rest.append((key, idx[~done]))
        return rest

    def best_so_far(self) -> dict[str, Any]:
        """The answer as it would be if the search stopped now (anytime)."""
        from .presentation import sequence_answer

        if self._answer is None:
            self.stop_reason = self.stop_reason or "stopped"
            return sequence_answer(self, stopped=True)
        return self._answer

    # -- nodes ---------------------------------------------------------------------------

    def candidates(self, node: Node, block: int) -> list[Candidate]:
        """Candidate poses of ``block`` on ``node``'s top block (the grid over its face, for each fitting yaw)."""
        req = self.request
        key = (node.depth > 0, tuple(node.sizes[node.support]), block)
        if key not in self._cands:
            q = node.nominal[node.support, 3:7]
            hu, hv = face_half_extents(node.sizes[node.support], q)[:2]
            self._cands[key] = candidates_for(req.blocks[block], hu, hv, req.grid, req.yaws)
        return self._cands[key]

    def allowed_blocks(self, node: Node) -> list[int]:
        placed = set(node.blocks)
        if self.request.order == "fixed":
            return [node.depth] if node.depth < len(self.request.blocks) else []
        return [b for b in range(len(self.request.blocks)) if b not in placed]

    def child(self, node: Node, block: int, c: int) -> Node:
        key = node.key + ((block, c),)
        found = self.nodes.get(key)
        if found is not None:
            return found
        grid = self.candidates(node, block)
        cand = grid[c] if c < len(grid) else self._extra[(node.key, block)][c - len(grid)]
        b = self.request.blocks[block]
        size = np.array(b.size_m, dtype=float)
        sizes = np.vstack([node.sizes, size[None]])
        xy, yaw = commanded(node.nominal[None, node.support], node.sizes[node.support], cand)
        nominal = drop_block(node.nominal[None], node.sizes, size, xy, yaw)[0]
        made = Node(key, node, cand, sizes, len(sizes) - 1, nominal, np.full(self.cap, -1, dtype=np.int8),
                    top=np.full(self.cap, np.nan), live=np.zeros(self.cap, dtype=bool))
        self.nodes[key] = made
        return made

    def children(self, node: Node) -> list[Node]:
        """The (block, candidate) children of a node; in a free order, a block after which the blocks left could
        not all be stacked is not tried (:func:`can_stack`: no rollout can rescue such a prefix)."""
        out = []
        for b in self.allowed_blocks(node):
            if self.request.order == "free":
                rest = [self.request.blocks[k] for k in range(len(self.request.blocks))
                        if k != b and k not in node.blocks]
                face = face_half_extents(np.array(self.request.blocks[b].size_m), np.array([0.0, 0.0, 0.0, 1.0]))
                if not can_stack(rest, face[0], face[1], self.request.yaws):
                    self.ruled_out.setdefault(node.key, set()).add(b)
                    continue
            out.extend(self.child(node, b, c) for c in range(len(self.candidates(node, b))))
        node.dead_end = not out and node.depth < self.request.steps
        return out

    def terminal(self, node: Node) -> bool:
        req = self.request
        if node.depth >= req.steps:
            return True
        if req.objective == "target":
            assert req.target_height is not None
            return float(tops_of(node.nominal[None], node.sizes)[0]) >= req.target_height - TARGET_TOLERANCE_M
        return False

    # -- estimates -----------------------------------------------------------------------

    def alive(self, node: Node, n: int) -> int:
        return int((node.stood[:n] == 1).sum())

    def success(self, node: Node, n: int) -> np.ndarray:
        """Per sample in [0, n): the objective's success indicator (complete, target) or achieved height."""
        req = self.request
        ok = node.stood[:n] == 1
        if node.dead_end:
            return np.zeros(n)
        if req.objective == "height":
            assert node.top is not None
            return np.where(ok, np.nan_to_num(node.top[:n]), 0.0) if self.terminal(node) else ok * 1.0
        if req.objective == "target" and self.terminal(node):
            assert node.top is not None and req.target_height is not None
            return (ok & (np.nan_to_num(node.top[:n]) >= req.target_height - TARGET_TOLERANCE_M)) * 1.0
        return ok * 1.0

    def value(self, node: Node, n: int) -> float:
        """The objective's estimate on samples [0, n): P(complete), P(reach the target) or E[height].

        A node not yet at the end of its sequence is valued by P(every step so far stood) (an optimistic value
        for the probability objectives); under ``height`` by that probability times the nominal top, so taller
        prefixes are preferred as the final height would be."""
        s = self.success(node, n)
        if self.request.objective == "height" and not self.terminal(node) and not node.dead_end:
            return float(s.mean()) * float(tops_of(node.nominal[None], node.sizes)[0])
        return float(s.mean())

    def p_step(self, node: Node, n: int) -> float:
        parent = node.parent
        assert parent is not None
        before = self.alive(parent, n)
        return self.alive(node, n) / before if before else 0.0

    def rank_key(self, node: Node, n: int) -> tuple:
        """Sort key (ascending = better): per-step threshold met, objective value, P(steps so far), then the
        candidate nearest its support's centre, then the lower indices (deterministic)."""
        clears = node.parent is None or self.p_step(node, n) >= self.request.step_threshold
        cand = node.candidate
        centre = round(math.hypot(cand.u, cand.v), 9) if cand is not None else 0.0
        return (not clears, -round(self.value(node, n), 12), -self.alive(node, n), centre, node.key)

    def final_key(self, node: Node, n: int) -> tuple:
        """Sort key of whole plans: objective value, P(every step stood), (for a target) fewer steps, then the plan
        whose poses are nearest
        their supports' centres in all, then the lower indices."""
        centre = sum(math.hypot(s.candidate.u, s.candidate.v) for s in self._chain(node) if s.candidate is not None)
        shorter = node.depth if self.request.objective == "target" else 0  # the target in fewer steps
        return (-round(self.value(node, n), 12), -self.alive(node, n), shorter, round(centre, 9), node.key)

    # -- the search ------------------------------------------------------------------------

    def _pass_schedule(self) -> list[tuple[int, int]]:
        req = self.request
        w, n = 1, min(self.cap, FIRST_PASS_SAMPLES)
        out = []
        while True:
            out.append((w, n))
            if w >= req.beam and n >= self.cap:
                return out
            w, n = min(req.beam, 2 * w), min(self.cap, 2 * n)

    def _looks(self, n: int) -> list[int]:
        looks = [min(n, FIRST_LOOK)]
        while looks[-1] < n:
            looks.append(min(n, 2 * looks[-1]))
        return looks

    def _need(self, nodes: list[Node], n: int) -> list[tuple[tuple, np.ndarray]]:
        """The rollouts that would make every node known on samples [0, n); parent-dead samples are set to fell."""
        wave = []
        for node in nodes:
            parent = node.parent
            assert parent is not None
            unknown = node.stood[:n] < 0
            dead = unknown & (parent.stood[:n] == 0)
            node.stood[:n][dead] = 0
            todo = np.flatnonzero(unknown & ~dead)
            if todo.size:
                wave.append((node.key, todo))
        return wave

    def _wave(self, wave: list[tuple[tuple, np.ndarray]]) -> Iterator[list[tuple[tuple, np.ndarray]]]:
        if not wave:
            return
        size = sum(len(idx) for _, idx in wave)
        if self.simulated + size > self.request.budget:
            self.exhausted = True
            raise _OutOfBudget
        yield wave

    def _run(self) -> Iterator[list[tuple[tuple, np.ndarray]]]:
        try:
            for width, n in self.passes:
                yield from self._one_pass(width, n)
        except _OutOfBudget:
            return

    def _one_pass(self, width: int, n: int) -> Iterator[list[tuple[tuple, np.ndarray]]]:
        forced = self._chain(self.search_best) if self.search_best is not None else []
        beam = [self.root]
        inc: Node = self.root  # the incumbent's prefix so far; always in the beam
        finished: list[Node] = []
        considered: dict[tuple, list[tuple[Node, int]]] = {}
        for depth in range(self.request.steps):
            for parent in beam:
                parent.consolidate()
            kids: list[Node] = []
            for parent in beam:
                got = self.children(parent)
                if parent.dead_end:
                    finished.append(parent)
                kids.extend(got)
            if not kids:
                break
            keep = [forced[depth]] if depth < len(forced) and forced[depth] in kids else []
            race = kids
            looks = self._looks(n)
            last_look: dict[tuple, int] = {}
            inc_child: Node | None = None
            for look in looks:
                yield from self._wave(self._need(race, look))
                for node in race:
                    last_look[node.key] = look
                race.sort(key=lambda node: self.rank_key(node, look))
                if inc_child is None and inc in beam:
                    inc_child = self._incumbent_child([k for k in kids if k.parent is inc], look, look >= n)
                    if inc_child is not None and inc_child not in keep:
                        keep.append(inc_child)
                    if inc_child is not None and inc_child not in kids:  # the centroid, off the grid
                        kids.append(inc_child)
                if self.best is None and inc_child is not None:  # with no finished pass, the incumbent's prefix
                    known = inc_child if (inc_child.stood[:look] >= 0).all() else self._incumbent_child(
                        [k for k in kids if k.parent is inc and k is not inc_child], look, True)
                    if known is not None:
                        self._note_partial(known, look)
                if look < n:
                    count = max(self._width_at(depth, width), math.ceil(len(race) * KEEP_FRACTION))
                    kept = self._select(race, count, look)
                    race = kept + [k for k in keep if k not in kept]
            chosen = self._select(race, self._width_at(depth, width), n)
            chosen += [k for k in keep if k not in chosen]
            for node in kids:
                considered.setdefault(node.parent.key, []).append((node, last_look.get(node.key, 0)))  # type: ignore[union-attr]
            beam = []
            for node in chosen:
                (finished if self.terminal(node) else beam).append(node)
            if inc_child is not None:
                inc = inc_child
            if not beam:
                break
        for parent in beam:  # the steps ran out (cannot happen: the last depth is terminal), kept for safety
            finished.append(parent)
        if not finished:
            return
        finished.sort(key=lambda node: self.final_key(node, n))
        self.search_best = finished[0]
        incumbent = inc if inc in finished else None
        self.incumbent = incumbent
        self.best, self.departure = self._answer_plan(self.search_best, incumbent, n)
        self.considered = considered
        self.passes_done.append({"beam": width, "samples": n, "rollouts_simulated": self.simulated,
                                 "value": self.value(self.best, n), "search_value": self.value(self.search_best, n),
                                 "departed": self.departure["departed"]})

    def _incumbent_child(self, kids: list[Node], look: int, last_look: bool) -> Node | None:
        """The incumbent's next step among ``kids`` (the children of the incumbent's prefix, known on samples
        [0, look)): the greedy's choice as the search can make it, for the block the greedy would place (the
        first listed of those left; in a free order the first not ruled out), by the paper's centroid rule: the
        pose at the centroid of the candidates whose P(step) may clear :data:`INCUMBENT_THRESHOLD`
        (:meth:`_may_clear`; of the yaw with
        the most of them; none clearing: the best ranked candidate). The centroid is a pose of its own, off the
        grid (a new child, rolled out from the next elimination round on), unless this is the last round, when it
        is the clearing candidate nearest the centroid. A function of the outcomes on the first look's samples,
        so every pass (and every worker count) makes the same incumbent."""
        if not kids:
            return None
        block = min(k.key[-1][0] for k in kids)
        mine = [k for k in kids if k.key[-1][0] == block]
        clear = [k for k in mine if self._may_clear(k, look)]
        if not clear:
            return min(mine, key=lambda k: self.rank_key(k, look))
        yaws = [k.candidate.yaw_rel for k in clear]  # type: ignore[union-attr]
        yaw = max(dict.fromkeys(yaws), key=yaws.count)
        clear = [k for k in clear if k.candidate.yaw_rel == yaw]  # type: ignore[union-attr]
        cu = float(np.mean([k.candidate.u for k in clear]))  # type: ignore[union-attr]
        cv = float(np.mean([k.candidate.v for k in clear]))  # type: ignore[union-attr]
        nearest = min(clear, key=lambda k: (round(math.hypot(k.candidate.u - cu, k.candidate.v - cv), 9),  # type: ignore[union-attr]
                                            round(math.hypot(k.candidate.u, k.candidate.v), 9), k.key))  # type: ignore[union-attr]
        if last_look or math.hypot(nearest.candidate.u - cu, nearest.candidate.v - cv) < 1e-9:  # type: ignore[union-attr]
            return nearest
        parent = nearest.parent
        assert parent is not None
        extra = self._extra.setdefault((parent.key, block), [])
        centroid = Candidate(round(cu, 12), round(cv, 12), yaw)
        if centroid not in extra:
            extra.append(centroid)
        return self.child(parent, block, len(self.candidates(parent, block)) + extra.index(centroid))

    def _may_clear(self, node: Node, look: int) -> bool:
        """Whether a step's P(step) may clear :data:`INCUMBENT_THRESHOLD` on samples [0, look): the Wilson 95% upper
        bound reaches it. The greedy judges each candidate on 40 samples; on the first look's 4, a point estimate
        would drop a safe cell whenever one sample falls (a cell of P 0.95 in one of five looks) and skew the
        centroid; with the bound, 3 of 4 clear and 2 of 4 do not."""
        parent = node.parent
        assert parent is not None
        before = self.alive(parent, look)
        return before > 0 and stats.wilson_interval(self.alive(node, look), before)[1] >= INCUMBENT_THRESHOLD

    def _answer_plan(self, alternative: Node, incumbent: Node | None, n: int) -> tuple[Node, dict[str, Any]]:
        """The plan to answer: the incumbent (the greedy-like plan) unless the search's best plan beats it beyond
        sampling noise on the same samples. Paired on samples [0, n) (common random numbers): ``wins`` samples
        where the alternative succeeds (or, under ``height``, is taller) and the incumbent does not, ``losses``
        the reverse; it departs if wins > losses and the exact two-sided sign test gives p < :data:`DEPART_P`.
        Under ``target`` a plan in fewer steps departs too unless it is significantly worse (the objective's
        preference, not a sampled estimate). With no look-ahead evidence the planner so makes the greedy's choice
        and cannot be worse than it by construction; where the evidence is strong (the ledge) it departs."""
        if incumbent is None or incumbent is alternative:
            return alternative, {"departed": False, "wins": 0, "losses": 0, "p": 1.0,
                                 "incumbent": incumbent is not None}
        a, b = self.success(alternative, n), self.success(incumbent, n)
        wins, losses = int((a > b + 1e-12).sum()), int((b > a + 1e-12).sum())
        p = sign_test_p(wins, losses)
        better = wins > losses and p < DEPART_P
        worse = losses > wins and p < DEPART_P
        shorter = self.request.objective == "target" and alternative.depth < incumbent.depth
        departed = better or (shorter and not worse)
        return (alternative if departed else incumbent), {"departed": departed, "wins": wins, "losses": losses,
                                                           "p": p, "incumbent": True}

    def _width_at(self, depth: int, width: int) -> int:
        """The beam's width at ``depth``: the pass's, but at least two at the first step (if the request's beam
        allows): the first step is the one executed, and a first pass one wide would be the greedy's choice."""
        return max(width, min(FIRST_STEP_WIDTH, self.request.beam)) if depth == 0 else width

    def _select(self, race: list[Node], count: int, n: int) -> list[Node]:
        """``count`` of the ranked children ``race`` (judged on samples [0, n)), for the next elimination round or
        the next beam: the best child of each distinct block order first (so a free order keeps several orders
        alive); then, among the children *tied* with the best (value within :func:`tie_tolerance`), the ones
        farthest from those chosen (their poses, step by step, in the supports' frames); then the rest by rank.

        Why spread among ties: the value so far cannot tell apart poses that all stand now, and breaking its ties
        by nearness to the centre (the rank's tie-break) would make the beam the greedy's choice repeated; the
        later steps need the pose far from it as often as near (the counterweight case, docs/sequence.md)."""
        chosen: list[Node] = []
        orders: set[tuple[int, ...]] = set()
        for node in race:
            if len(chosen) >= count:
                break
            if node.blocks not in orders:
                chosen.append(node)
                orders.add(node.blocks)
        if race and len(chosen) < count:
            best = self.value(race[0], n)
            tol = tie_tolerance(n)
            tied = [node for node in race if node not in chosen and self.value(node, n) >= best - tol]
            while tied and len(chosen) < count:
                far = max(range(len(tied)), key=lambda i: (min(pose_distance(tied[i], c) for c in chosen), -i))
                chosen.append(tied.pop(far))
        for node in race:
            if len(chosen) >= count:
                break
            if node not in chosen:
                chosen.append(node)
        return sorted(chosen, key=lambda node: self.rank_key(node, n))

    def _note_partial(self, node: Node, look: int) -> None:
        cur = self.best_partial
        if cur is None or node.depth >= cur.depth:
            self.best_partial = node
            self._partial_look = look

    @staticmethod
    def _chain(node: Node | None) -> list[Node]:
        out = []
        while node is not None and node.parent is not None:
            out.append(node)
            node = node.parent
        return out[::-1]

    # -- jobs ------------------------------------------------------------------------------

    def _pack(self, wave: list[tuple[tuple, np.ndarray]]) -> list[RolloutJob]:
        """A wave's (node, samples) into jobs of one scene each, at most ``job_rollouts`` rollouts."""
        by_scene: dict[tuple[int, ...], list[tuple[tuple, np.ndarray]]] = {}
        for key, idx in wave:
            by_scene.setdefault(self.nodes[key].blocks, []).append((key, idx))
        jobs = []
        for blocks, segments in by_scene.items():
            scene = scene_for(self.request.tower, [self.request.blocks[b] for b in blocks])
            current: list[tuple[tuple, np.ndarray]] = []
            size = 0

            def flush() -> None:
                nonlocal current, size
                if not current:
                    return
                poses = np.concatenate([self._initial(key, idx) for key, idx in current])
                jobs.append(RolloutJob(self._next_key, scene, poses, self.settings, tag=("sequence", len(current))))
                self._jobs[self._next_key] = list(current)
                self._next_key += 1
                self.planned += size
                current, size = [], 0

            for key, idx in segments:
                lo = 0
                while lo < len(idx):
                    take = min(len(idx) - lo, self.job_rollouts - size)
                    part = idx[lo:lo + take]
                    current.append((key, part))
                    self.nodes[key].live[part] = True  # type: ignore[index]
                    size += take
                    lo += take
                    if size >= self.job_rollouts:
                        flush()
            flush()
        return jobs

    def _initial(self, key: tuple, idx: np.ndarray) -> np.ndarray:
        node = self.nodes[key]
        parent = node.parent
        assert parent is not None and node.candidate is not None
        block = self.request.blocks[key[-1][0]]
        return step_initial_poses(self.request, parent.depth, parent.worlds(idx), parent.sizes, parent.support,
                                  block, node.candidate, idx)
