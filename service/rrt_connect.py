"""RRT-Connect (Kuffner & LaValle 2000) drawing its samples from Algorithm 1 (``ExemplarSampler``).

The iterations run in compiled code (``service._grow``) over samples drawn ahead in batches: nearest
neighbour, EXTEND, CONNECT and their motion checks, with the collision checker's own compiled tests, so a call
from Python checks hundreds of states instead of a handful. A step whose states those tests leave to FCL (a
scene of meshes or primitives near contact) runs here in Python with ``CollisionChecker`` itself. Either way
every verdict is the checker's and the trees grow exactly as the Python loop (``compiled=False``) grows them
from the same samples: the samples do not depend on the trees, so drawing them ahead changes nothing but how
many the sampler draws past the last one used.
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np

from . import _grow
from .collision import CollisionChecker, bisection_order
from .sampler import ExemplarSampler, SamplerSettings

# Samples drawn per batch, doubled while a batch is used up within one compiled call: a compiled call costs
# ~13 us to enter, a sample 5-150 us to draw (SampleFree checks its draws; the dear ones are on hard problems,
# whose plans are long), and the draws past the path are lost. 4 instead of 16 measured no faster over HTTP.
# A compiled call aims to return within _CALL_SECONDS so that the deadline is looked at often enough.
_FIRST_BATCH = 16
_MAX_BATCH = 256
_CALL_SECONDS = 0.002
# When at least this many steps, and more than this share of the iterations, were handed back for FCL, the rest
# of the plan runs in Python: each hand-back repeats the compiled pass that found it needs FCL.
_HAND_BACK_MIN = 3
_HAND_BACK_SHARE = 0.1
_TREE_CAP = 4096  # nodes per tree before the arrays double


@functools.lru_cache(maxsize=64)
def _orders(most: int) -> tuple[np.ndarray, np.ndarray]:
    """Every ``bisection_order(s)`` for s = 1..most, concatenated: (sum s,) fractions and (most + 1,) offsets."""
    parts = [bisection_order(s) for s in range(1, most + 1)]
    off = np.zeros(most + 1, np.int64)
    off[1:] = np.cumsum([len(p) for p in parts])
    return np.concatenate(parts), off


class _Trees:
    """The two trees: nodes (2, cap, dof), parent (2, cap) int64 (-1 at a root), counts (2,)."""

    def __init__(self, chains: tuple[list, list], dof: int, cap: int):
        cap = max(cap, 2 * max(len(c) for c in chains))
        self.nodes = np.empty((2, cap, dof))
        self.parent = np.full((2, cap), -1, np.int64)
        self.counts = np.zeros(2, np.int64)
        for t, chain in enumerate(chains):
            self.nodes[t, : len(chain)] = chain
            self.parent[t, : len(chain)] = np.arange(-1, len(chain) - 1)
            self.counts[t] = len(chain)

    def reserve(self, extra: int) -> None:
        """Room for ``extra`` more nodes in each tree."""
        need = int(self.counts.max()) + extra
        cap = self.nodes.shape[1]
        if need <= cap:
            return
        while cap < need:
            cap *= 2
        nodes = np.empty((2, cap, self.nodes.shape[2]))
        parent = np.full((2, cap), -1, np.int64)
        nodes[:, : self.nodes.shape[1]] = self.nodes
        parent[:, : self.parent.shape[1]] = self.parent
        self.nodes, self.parent = nodes, parent

    def add(self, t: int, q: np.ndarray, up: int) -> int:
        self.reserve(1)
        i = int(self.counts[t])
        self.nodes[t, i] = q
        self.parent[t, i] = up
        self.counts[t] = i + 1
        return i

    def nearest(self, t: int, q: np.ndarray) -> tuple[int, float]:
        d = np.linalg.norm(self.nodes[t, : self.counts[t]] - q, axis=1)
        i = int(np.argmin(d))
        return i, float(d[i])

    def trace(self, t: int, i: int) -> list[np.ndarray]:
        out = []
        while i != -1:
            out.append(self.nodes[t, i].copy())
            i = int(self.parent[t, i])
        return out

    def path(self, a: int, new_a: int, new_b: int) -> np.ndarray:
        """Start tree's root -> goal tree's root through the joined nodes (tree 0 is rooted at the start)."""
        pa, pb = self.trace(a, new_a), self.trace(1 - a, new_b)
        return np.array(pa[::-1] + pb[1:] if a == 0 else pb[::-1] + pa[1:])


class _Steps:
    """EXTEND and CONNECT in Python, with the checker (the compiled loop's fallback and ``compiled=False``)."""

    def __init__(self, trees: _Trees, checker: CollisionChecker, step: float, res: float):
        self.trees, self.checker, self.step, self.res = trees, checker, step, res

    def extend(self, t: int, q: np.ndarray) -> tuple[int | None, bool]:
        """One step towards q: (index of the new node or None, reached)."""
        i, d = self.trees.nearest(t, q)
        near = self.trees.nodes[t, i]
        new = q if d <= self.step else near + (q - near) * (self.step / d)
        if self.checker.motion_valid(near, new, self.res):
            return self.trees.add(t, new, i), d <= self.step
        return None, False

    def connect(self, t: int, q: np.ndarray) -> tuple[int | None, bool]:
        """CONNECT: EXTEND towards q until q is reached or a step is blocked, the whole line checked in one
        compiled call (each step's states as its own motion check would take them, the steps in order from the
        tree, stopping at the first contact). Returns (index of the last node added or None, reached)."""
        i, d = self.trees.nearest(t, q)
        near = self.trees.nodes[t, i].copy()
        if d <= self.step:
            return self.extend(t, q)
        step, res = self.step, self.res
        ts = np.minimum(np.arange(1, int(np.ceil(d / step)) + 1) * (step / d), 1.0)
        ts[-1] = 1.0
        ends = near + ts[:, None] * (q - near)
        starts = np.vstack([near[None], ends[:-1]])
        counts = np.maximum(1, np.ceil(np.max(np.abs(ends - starts), axis=1) / res).astype(np.int64))
        qs = np.concatenate([a + (b - a) * bisection_order(int(n))[:, None] for a, b, n in zip(starts, ends, counts)])
        free = self.checker.free_prefix(qs)
        done = int(np.searchsorted(np.cumsum(counts), free, side="right"))  # steps whose every state is free
        last = None
        up = i
        for k in range(done):
            up = last = self.trees.add(t, ends[k], up)
        return last, done == len(ends)

    def iterate(self, a: int, q: np.ndarray) -> tuple[np.ndarray | None, int]:
        """One RRT-Connect iteration on sample q with tree a extending: (path or None, the next tree a)."""
        new_a, _ = self.extend(a, q)
        if new_a is None:
            return None, 1 - a
        return self.finish(a, new_a)

    def finish(self, a: int, new_a: int) -> tuple[np.ndarray | None, int]:
        """The iteration's CONNECT of tree b towards tree a's new node."""
        new_b, reached = self.connect(1 - a, self.trees.nodes[a, new_a].copy())
        if new_b is not None and reached:
            return self.trees.path(a, new_a, new_b), a
        return None, 1 - a


class _Scratch:
    """The compiled loop's buffers for one plan: a CONNECT line is at most the joint box's diagonal long,
    ``line`` steps of at most ``most`` states each (a step's max-norm is at most its L2 length ``step``)."""

    def __init__(self, joint_limits: np.ndarray, checks: int, step: float, resolution: float):
        dof = len(joint_limits)
        line = int(math.ceil(float(np.linalg.norm(np.ptp(joint_limits, axis=1))) / step)) + 1
        most = int(math.ceil(step / resolution)) + 2
        self.orders, self.order_off = _orders(most)
        self.room = line + 1  # the most nodes one iteration adds to a tree
        n = line * most
        self.qs = np.empty((n, dof))
        self.need = np.empty((n, checks), np.bool_)
        self.hit = np.zeros(n, np.bool_)
        self.poses = np.empty((n, dof, 4, 4))
        self.line_ends = np.empty((line, dof))
        self.line_counts = np.empty(line, np.int64)


def rrt_connect(start: np.ndarray, goal: np.ndarray, checker: CollisionChecker, sampler: ExemplarSampler,
                step: float, budget: float, resolution: float, seeds: tuple[list, list] | None = None,
                compiled: bool = True) -> np.ndarray | None:
    """A path (M, dof) from start to goal whose segments are motion-checked at ``resolution`` (max-norm rad),
    or None when ``budget`` seconds run out. ``step``: the most one EXTEND moves (L2 rad). ``seeds``: (start
    tree's chain, goal tree's chain), each rooted at its end and already motion-checked; the trees start as
    these chains instead of single roots. ``compiled=False``: every iteration in Python (the reference)."""
    deadline = time.perf_counter() + budget
    dof = len(start)
    trees = _Trees(seeds or ([np.asarray(start, float)], [np.asarray(goal, float)]), dof, _TREE_CAP)
    steps = _Steps(trees, checker, step, resolution)
    tests = checker.compiled_tests() if compiled else None
    a = 0
    if tests is None:
        return _python_loop(steps, sampler, a, deadline, iter(()))
    scratch = _Scratch(checker.robot.joint_limits, tests.checks, step, resolution)
    samples = np.empty((0, dof))
    k = 0
    batch = _FIRST_BATCH
    per_state = 1e-5  # seconds a state, refined from the calls made
    spent_states, spent_seconds = 0, 0.0
    used = handed_back = 0
    while True:
        now = time.perf_counter()
        if now >= deadline:
            return None
        if handed_back >= _HAND_BACK_MIN and handed_back > _HAND_BACK_SHARE * used:
            # most steps need FCL (a scene of primitives near contact): Python alone wastes no compiled pass
            return _python_loop(steps, sampler, a, deadline, iter(samples[k:]))
        if k >= len(samples):
            samples = np.array([sampler.sample()[0] for _ in range(batch)])
            k = 0
        max_states = max(8, int(min(_CALL_SECONDS, 0.5 * (deadline - now)) / per_state))
        t = time.perf_counter()
        k0 = k
        outcome, k, a, new_a, new_b, n = _grow.grow(
            trees.nodes, trees.parent, trees.counts, a, samples, k, step, resolution, scratch.orders,
            scratch.order_off, scratch.room, max_states, tests.head, tests.tail, tests.resolve, tests.has_scene,
            tests.margin, scratch.qs, scratch.need, scratch.hit, scratch.poses, scratch.line_ends, scratch.line_counts,
            tests.threads)
        dt = time.perf_counter() - t
        checker.stats.states += n
        checker.stats.seconds += dt  # the compiled loop's tree work (nearest neighbour) counts as checking
        spent_states += n
        spent_seconds += dt
        used += k - k0
        if spent_states:
            per_state = max(spent_seconds / spent_states, 1e-7)
        if outcome == _grow.FOUND:
            return trees.path(a, new_a, new_b)
        if outcome == _grow.SAMPLES_USED:
            batch = min(2 * batch, _MAX_BATCH)
        elif outcome == _grow.ROOM:
            trees.reserve(2 * scratch.room)
        elif outcome in (_grow.EXTEND_TO_FCL, _grow.CONNECT_TO_FCL):
            handed_back += 1
            if outcome == _grow.EXTEND_TO_FCL:
                path, a = steps.iterate(a, samples[k])
            else:
                path, a = steps.finish(a, new_a)
            if path is not None:
                return path
            k += 1
            used += 1


def _python_loop(steps: _Steps, sampler: ExemplarSampler, a: int, deadline: float, drawn) -> np.ndarray | None:
    """RRT-Connect's iterations in Python until the deadline, on the samples ``drawn`` ahead first."""
    while time.perf_counter() < deadline:
        q = next(drawn, None)
        path, a = steps.iterate(a, sampler.sample()[0] if q is None else q)
        if path is not None:
            return path
    return None


def warm_rrt_connect(checker: CollisionChecker) -> None:
    """Compile (or load from numba's cache) the compiled loop for this checker's kind of arguments: one short
    plan from the zero state, whatever its outcome (the first call happens before any deadline is looked at)."""
    robot = checker.robot
    q = np.zeros(robot.dof)
    sampler = ExemplarSampler(None, robot.joint_limits, checker.is_valid, SamplerSettings(),
                              np.random.default_rng(0), goal=q + 0.1, check_many=checker.check)
    rrt_connect(q, q + 0.1, checker, sampler, 0.6, 0.01, 0.02)
