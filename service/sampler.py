"""Algorithm 1 of the paper: Gaussian sampling around exemplars with a growing sigma, then uniform.

Given exemplars q_bar (K x 7, path order, radians), a schedule
sigma_0 = 0 < sigma_1 < ... < sigma_k and m draws per level:

* draw h = 1, 2, ...: level s = floor((h - 1) / m); while s <= k, the draw is
  q ~ N(q_bar_j, sigma_s^2 I) (clipped to the joint limits), kept only if valid
  (SampleFree: an invalid draw is rejected and the next draw is taken);
* a level whose m draws yield no valid state means N(q_bar, sigma_s I) does not
  meet C_free where it should: the model "likely failed", and sampling switches
  to uniform for good (the paper's fallback, no tuned mixing ratio);
* after level k, uniform sampling (SampleFree(U(C))) for good.

Which exemplar j: ``round_robin`` walks the exemplars in path order (every
exemplar gets the same share and the tree grows along the path), ``random``
picks uniformly. The oracle benchmark compares both.

True-goal samples are the planner's ordinary goal bias (OMPL's RRT default
0.05), drawn before Algorithm 1 is consulted; they are counted separately.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Callable

import numpy as np


class SampleKind(str, Enum):
    LEARNED = "learned"
    UNIFORM = "uniform"
    GOAL = "goal"


class ExemplarChoice(str, Enum):
    ROUND_ROBIN = "round_robin"
    RANDOM = "random"


class SamplerError(ValueError):
    """Malformed sampler settings or exemplars."""


@dataclass(frozen=True)
class SamplerSettings:
    """sigmas: the schedule in radians (sigma_0 must be 0, strictly increasing); m: draws per level."""

    sigmas: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2, 0.4)
    samples_per_level: int = 32
    choice: ExemplarChoice = ExemplarChoice.ROUND_ROBIN
    goal_bias: float = 0.05
    uniform_tries: int = 20  # SampleFree(U): give up after this many invalid draws and return the last one
    # SampleFree(U) with a batch checker: draws checked per call (handed out in order, as draws one at a time
    # would be), doubled at each call up to uniform_batch_max: one compiled call for 8 states costs little more
    # than one for a single state, and the collision tests share a batch among threads only when it is large
    # (uniform draws: 28 us a state in batches of 8, 16 in 64, 13 in 512 on two threads); a short plan checks
    # few draws it never uses.
    uniform_batch: int = 8
    uniform_batch_max: int = 256
    # service.repair: an exemplar in collision becomes the nearest valid of repair_draws draws around it at
    # each of these sigmas (rad), smallest first; () leaves the generator's rows as they are (the paper).
    repair_sigmas: tuple[float, ...] = (0.02, 0.05, 0.1)
    repair_draws: int = 8

    def __post_init__(self) -> None:
        s = np.asarray(self.sigmas, float)
        if len(s) == 0 or s[0] != 0.0 or np.any(np.diff(s) <= 0) or not np.all(np.isfinite(s)):
            raise SamplerError("sigmas must start at 0 and strictly increase")
        if self.samples_per_level < 1:
            raise SamplerError("samples_per_level must be >= 1")
        if self.uniform_tries < 1 or self.uniform_batch < 1:
            raise SamplerError("uniform_tries and uniform_batch must be >= 1")
        if self.uniform_batch_max < self.uniform_batch:
            raise SamplerError("uniform_batch_max must be >= uniform_batch")
        if not (0.0 <= self.goal_bias < 1.0):
            raise SamplerError("goal_bias must be in [0, 1)")
        r = np.asarray(self.repair_sigmas, float)
        if not (np.all(np.isfinite(r)) and np.all(r > 0)) or self.repair_draws < 1:
            raise SamplerError("repair_sigmas must be positive and finite, repair_draws >= 1")

    @property
    def levels(self) -> int:
        return len(self.sigmas)


@dataclass
class SamplerStats:
    """What Algorithm 1 did: per-level draws and valid draws, level reached, fallback."""

    levels: int
    exemplars: int = 0
    draws_per_level: list[int] = field(default_factory=list)
    valid_per_level: list[int] = field(default_factory=list)
    learned: int = 0
    uniform: int = 0
    goal: int = 0
    level_reached: int = 0
    fell_back: bool = False  # a level produced no valid sample: the model likely failed
    exhausted: bool = False  # all k levels used, uniform from then on
    # Learned RRT-Connect: exemplars joined to the start / goal trees before searching, and whether
    # that chain alone was a path (planner.exemplar_chain).
    chain_nodes: int = 0
    chain_complete: bool = False
    # The generated exemplars (unique rows, radians), whichever the planner used them for.
    exemplar_states: list | None = None
    # The exemplars Algorithm 1 and the chain used: the generated rows, those in collision moved next to them
    # (service.repair); how many rows were in collision and how many of those were moved.
    sampled_exemplar_states: list | None = None
    exemplars_invalid: int = 0
    exemplars_repaired: int = 0

    def __post_init__(self) -> None:
        if not self.draws_per_level:
            self.draws_per_level = [0] * self.levels
            self.valid_per_level = [0] * self.levels

    def as_dict(self) -> dict:
        return {
            "levels": self.levels,
            "exemplars": self.exemplars,
            "samples_per_level": list(self.draws_per_level),
            "valid_per_level": list(self.valid_per_level),
            "learned_samples": self.learned,
            "uniform_samples": self.uniform,
            "goal_samples": self.goal,
            "level_reached": self.level_reached,
            "fell_back": self.fell_back,
            "chain_nodes": self.chain_nodes,
            "chain_complete": self.chain_complete,
            "exemplar_states": self.exemplar_states,
            "sampled_exemplar_states": self.sampled_exemplar_states,
            "exemplars_invalid": self.exemplars_invalid,
            "exemplars_repaired": self.exemplars_repaired,
        }


def unique_exemplars(exemplars: np.ndarray) -> np.ndarray:
    """(K, 7) or (P, K, 7) -> (K', 7): rows in order, consecutive and exact duplicates dropped."""
    ex = np.asarray(exemplars, float)
    if ex.ndim == 3:
        ex = ex.reshape(-1, ex.shape[-1])
    if ex.ndim != 2 or ex.shape[0] == 0:
        raise SamplerError(f"exemplars must be (K, dof) or (P, K, dof), got {np.shape(exemplars)}")
    if not np.all(np.isfinite(ex)):
        raise SamplerError("exemplars contain NaN or inf")
    _, first = np.unique(np.round(ex, 9), axis=0, return_index=True)
    return ex[np.sort(first)]


class ExemplarSampler:
    """Draws states by Algorithm 1. ``is_valid(q (7,)) -> bool`` is SampleFree's test.

    ``exemplars`` may be None (pure uniform sampling with the same bookkeeping).
    """

    def __init__(
        self,
        exemplars: np.ndarray | None,
        joint_limits: np.ndarray,
        is_valid: Callable[[np.ndarray], bool],
        settings: SamplerSettings,
        rng: np.random.Generator,
        goal: np.ndarray | None = None,
        first_level: int = 0,
        check_many: Callable[[np.ndarray], np.ndarray] | None = None,
    ):
        """``first_level``: start the schedule at sigma_{first_level} (RRT-Connect's gap: its exemplars
        were already checked by the chain, so sigma_0's exact copies of them add nothing). ``check_many``
        (``qs (N, dof) -> (N,) bool``, True = valid): SampleFree(U)'s test for a batch of uniform draws at
        once (the same verdicts as ``is_valid``, fewer calls)."""
        if not 0 <= first_level < settings.levels:
            raise SamplerError(f"first_level must be in [0, {settings.levels})")
        self.limits = np.asarray(joint_limits, float)
        self.ex = None if exemplars is None else unique_exemplars(exemplars)
        if self.ex is not None and self.ex.shape[1] != len(self.limits):
            raise SamplerError(f"exemplars have {self.ex.shape[1]} columns but the robot has {len(self.limits)} joints")
        self.is_valid = is_valid
        self.check_many = check_many
        # SampleFree(U)'s stream with check_many: draws checked ahead and the next one to look at
        self._draws_ahead = np.empty((0, len(self.limits)))
        self._valid_ahead = np.empty(0, bool)
        self._next_draw = 0
        self._batch = settings.uniform_batch  # the next batch's size
        self.settings = settings
        self.rng = rng
        self.goal = None if goal is None else np.asarray(goal, float)
        self.stats = SamplerStats(levels=settings.levels, exemplars=0 if self.ex is None else len(self.ex))
        self._draws = first_level * settings.samples_per_level  # h - 1
        self._next = 0  # round-robin cursor
        self._uniform_only = self.ex is None

    @property
    def level(self) -> int:
        return self._draws // self.settings.samples_per_level

    def _switch_level_if_needed(self) -> None:
        m = self.settings.samples_per_level
        if self._draws % m == 0 and self._draws > 0:
            finished = self._draws // m - 1
            if self.stats.valid_per_level[finished] == 0:
                self.stats.fell_back = True
                self._uniform_only = True
            elif finished + 1 >= self.settings.levels:
                self.stats.exhausted = True
                self._uniform_only = True

    def _uniform(self) -> np.ndarray:
        """SampleFree(U(C)): up to ``uniform_tries`` draws; if none is valid the last one is returned
        (the planner's motion check rejects it), so a sample is always produced in bounded time."""
        self.stats.uniform += 1
        if self.check_many is not None:
            return self._uniform_batched()
        for _ in range(self.settings.uniform_tries):
            q = self.rng.uniform(self.limits[:, 0], self.limits[:, 1])
            if self.is_valid(q):
                break
        return q

    def _uniform_batched(self) -> np.ndarray:
        """_uniform over a stream of draws checked in batches (``uniform_batch`` first, doubled up to
        ``uniform_batch_max``): the stream's next valid draw, or the ``uniform_tries``-th invalid draw in a row
        (as one draw after another would give, on the same stream; the draws checked but not yet reached wait
        for the next sample)."""
        drawn = 0  # the first valid draw, or the uniform_tries-th draw of this sample whatever it is
        while True:
            if self._next_draw >= len(self._draws_ahead):
                n = self._batch
                self._batch = min(2 * n, self.settings.uniform_batch_max)
                qs = self.rng.uniform(self.limits[:, 0], self.limits[:, 1], size=(n, len(self.limits)))
                self._draws_ahead, self._valid_ahead = qs, np.asarray(self.check_many(qs), bool)
                self._next_draw = 0
            i = self._next_draw
            self._next_draw += 1
            drawn += 1
            if self._valid_ahead[i] or drawn >= self.settings.uniform_tries:
                return self._draws_ahead[i]

    def sample(self) -> tuple[np.ndarray, SampleKind]:
        """One state for the planner and what it is."""
        if self.goal is not None and self.rng.random() < self.settings.goal_bias:
            self.stats.goal += 1
            return self.goal.copy(), SampleKind.GOAL
        while not self._uniform_only:
            s = self.level
            sigma = self.settings.sigmas[s]
            if self.settings.choice is ExemplarChoice.ROUND_ROBIN:
                j = self._next % len(self.ex)
                self._next += 1
            else:
                j = int(self.rng.integers(len(self.ex)))
            q = self.ex[j] + (self.rng.normal(0.0, sigma, size=self.ex.shape[1]) if sigma > 0 else 0.0)
            q = np.clip(q, self.limits[:, 0], self.limits[:, 1])
            self._draws += 1
            self.stats.draws_per_level[s] += 1
            self.stats.level_reached = s
            ok = self.is_valid(q)
            if ok:
                self.stats.valid_per_level[s] += 1
            self._switch_level_if_needed()
            if ok:
                self.stats.learned += 1
                return q, SampleKind.LEARNED
        return self._uniform(), SampleKind.UNIFORM
