"""service.sampler: Algorithm 1 (levels, SampleFree, fallback, exhaustion), exemplar order, goal bias, stats."""

from __future__ import annotations

import numpy as np
import pytest

from service.sampler import (
    ExemplarChoice,
    ExemplarSampler,
    SampleKind,
    SamplerError,
    SamplerSettings,
    SamplerStats,
    unique_exemplars,
)

LIMITS = np.array([[-1.7, 1.7], [-2.1, 1.0], [-3.0, 3.0], [-0.05, 2.6], [-3.0, 3.0], [-1.5, 2.0], [-3.0, 3.0]])


class CountingValidity:
    """SampleFree's test with a call log: valid unless ``blocked(q)``."""

    def __init__(self, blocked=lambda q: False):
        self.blocked = blocked
        self.calls: list[np.ndarray] = []

    def __call__(self, q) -> bool:
        self.calls.append(np.array(q, float))
        return not self.blocked(np.asarray(q, float))


def _exemplars(k=4, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    mid, half = LIMITS.mean(1), 0.25 * (LIMITS[:, 1] - LIMITS[:, 0])  # well inside the limits
    start = rng.uniform(mid - half, mid + half)
    goal = rng.uniform(mid - half, mid + half)
    return np.linspace(start, goal, k)


def _sampler(ex, valid, *, sigmas=(0.0, 0.1, 0.3), m=8, goal_bias=0.0, goal=None, seed=0, **kw):
    settings = SamplerSettings(sigmas=sigmas, samples_per_level=m, goal_bias=goal_bias, **kw)
    return ExemplarSampler(ex, LIMITS, valid, settings, np.random.default_rng(seed), goal=goal)


def _draw(s, n):
    return [s.sample() for _ in range(n)]


# ----------------------------------------------------------------------------- schedule


def test_level_zero_draws_are_exactly_the_exemplars_in_path_order():
    ex = _exemplars(4)
    valid = CountingValidity()
    s = _sampler(ex, valid, m=8)
    out = _draw(s, 8)
    assert all(kind is SampleKind.LEARNED for _, kind in out)
    np.testing.assert_array_equal(np.array([q for q, _ in out]), np.concatenate([ex, ex]))  # round robin
    assert len(valid.calls) == 8  # SampleFree checked every draw
    assert s.stats.draws_per_level == [8, 0, 0] and s.stats.valid_per_level == [8, 0, 0]
    assert s.stats.level_reached == 0


def test_levels_advance_every_m_draws_with_their_sigma():
    ex = _exemplars(3)
    m = 3000
    s = _sampler(ex, CountingValidity(), sigmas=(0.0, 0.05, 0.2), m=m)
    out = np.array([q for q, _ in _draw(s, 3 * m)])
    assert s.stats.draws_per_level == [m, m, m]
    which = np.arange(3 * m) % 3  # round robin
    dev = out - ex[which]
    np.testing.assert_array_equal(dev[:m], 0.0)
    for level, sigma in ((1, 0.05), (2, 0.2)):
        d = dev[level * m : (level + 1) * m]
        assert np.all(np.abs(d.mean(0)) < 4 * sigma / np.sqrt(m))
        np.testing.assert_allclose(d.std(0), sigma, rtol=0.08)  # exemplars are far from the limits: no clipping
    assert s.stats.level_reached == 2


def test_after_the_last_level_only_uniform():
    ex = _exemplars(2)
    valid = CountingValidity()
    s = _sampler(ex, valid, sigmas=(0.0, 0.1), m=5)
    kinds = [k for _, k in _draw(s, 10)]
    assert kinds == [SampleKind.LEARNED] * 10
    assert s.stats.exhausted and not s.stats.fell_back
    calls_before = len(valid.calls)
    more = _draw(s, 200)
    assert all(k is SampleKind.UNIFORM for _, k in more)
    assert s.stats.draws_per_level == [5, 5]  # no more Gaussian draws
    assert len(valid.calls) - calls_before == 200  # each uniform sample checked (all valid here)
    qs = np.array([q for q, _ in more])
    assert np.all(qs >= LIMITS[:, 0]) and np.all(qs <= LIMITS[:, 1])
    # uniform spreads over the whole space, far beyond the exemplars
    assert np.all(qs.max(0) - qs.min(0) > 0.8 * (LIMITS[:, 1] - LIMITS[:, 0]))


def test_fallback_when_exemplars_are_inside_an_obstacle():
    """Every state within 0.5 rad of an exemplar is invalid: level 0 yields nothing -> uniform for good."""
    ex = _exemplars(4)

    def blocked(q):
        return np.min(np.linalg.norm(ex - q, axis=1)) < 0.5

    valid = CountingValidity(blocked)
    m = 6
    s = _sampler(ex, valid, sigmas=(0.0, 0.05, 0.1), m=m)
    q, kind = s.sample()
    assert kind is SampleKind.UNIFORM and not blocked(q)
    # exactly m Gaussian draws were tried (all rejected), then uniform
    np.testing.assert_array_equal(np.array(valid.calls[:m]), np.concatenate([ex, ex[:2]]))
    assert s.stats.fell_back and not s.stats.exhausted
    assert s.stats.draws_per_level == [m, 0, 0] and s.stats.valid_per_level == [0, 0, 0]
    assert s.stats.learned == 0
    rest = _draw(s, 300)
    assert all(k is SampleKind.UNIFORM for _, k in rest)
    assert s.stats.draws_per_level == [m, 0, 0]  # never back to the exemplars
    assert s.stats.uniform == 301


def test_fallback_at_a_later_level():
    """Only the exemplars themselves are valid: level 0 succeeds, level 1 yields nothing -> fallback."""
    ex = _exemplars(3)

    def blocked(q):
        return np.min(np.abs(ex - q).max(axis=1)) > 0.0  # anything but an exact exemplar

    valid = CountingValidity(blocked)
    s = _sampler(ex, valid, sigmas=(0.0, 0.2, 0.4), m=4, uniform_tries=3)
    out = _draw(s, 4)
    assert all(k is SampleKind.LEARNED for _, k in out)
    q, kind = s.sample()  # level 1: 4 rejected draws, then uniform
    assert kind is SampleKind.UNIFORM
    assert s.stats.draws_per_level == [4, 4, 0] and s.stats.valid_per_level == [4, 0, 0]
    assert s.stats.fell_back and s.stats.level_reached == 1
    # SampleFree(U) gives up after (about) uniform_tries invalid draws
    assert 4 + 4 + 2 <= len(valid.calls) <= 4 + 4 + 3


def test_a_level_with_some_valid_draws_does_not_fall_back():
    ex = _exemplars(2)
    flip = iter([False, True] * 1000)
    s = _sampler(ex, lambda q: next(flip), sigmas=(0.0, 0.1), m=4)
    kinds = [k for _, k in _draw(s, 4)]
    assert kinds == [SampleKind.LEARNED] * 4  # 8 draws, every other one valid
    assert s.stats.draws_per_level == [4, 4] and s.stats.valid_per_level == [2, 2]
    assert s.stats.exhausted and not s.stats.fell_back


def test_round_robin_visits_exemplars_in_path_order_across_levels():
    ex = _exemplars(5)
    valid = CountingValidity()
    s = _sampler(ex, valid, sigmas=(0.0, 1e-4), m=7)
    _draw(s, 14)
    nearest = [int(np.argmin(np.linalg.norm(ex - q, axis=1))) for q in valid.calls]
    assert nearest == [i % 5 for i in range(14)]


def test_random_choice_uses_every_exemplar():
    ex = _exemplars(5)
    valid = CountingValidity()
    s = _sampler(ex, valid, sigmas=(0.0,), m=500, choice=ExemplarChoice.RANDOM)
    _draw(s, 500)
    idx = [int(np.argmin(np.linalg.norm(ex - q, axis=1))) for q in valid.calls]
    counts = np.bincount(idx, minlength=5)
    assert np.all(counts > 60) and idx[:5] != [0, 1, 2, 3, 4]


def test_gaussian_draws_are_clipped_to_the_joint_limits():
    ex = np.array([LIMITS[:, 1], LIMITS[:, 0]])  # exemplars at the limits
    valid = CountingValidity()
    s = _sampler(ex, valid, sigmas=(0.0, 1.0), m=200)
    _draw(s, 400)
    qs = np.array(valid.calls)
    assert np.all(qs >= LIMITS[:, 0]) and np.all(qs <= LIMITS[:, 1])


def test_exemplars_are_deduplicated_in_order():
    ex = _exemplars(4)
    dup = np.array([ex[0], ex[0], ex[1], ex[2], ex[1], ex[3], ex[3]])
    np.testing.assert_array_equal(unique_exemplars(dup), ex)
    np.testing.assert_array_equal(unique_exemplars(np.stack([ex, ex])), ex)  # (P, K, 7) proposals
    s = _sampler(dup, CountingValidity())
    assert s.stats.exemplars == 4


# ----------------------------------------------------------------------------- goal bias and stats


def test_goal_bias_fraction_and_exact_goal_samples():
    ex = _exemplars(3)
    goal = np.full(7, 0.25)
    n = 20000
    s = _sampler(ex, CountingValidity(), sigmas=(0.0, 0.1), m=50, goal_bias=0.05, goal=goal, seed=3)
    out = _draw(s, n)
    goals = [q for q, k in out if k is SampleKind.GOAL]
    frac = len(goals) / n
    print(f"\ngoal-sample fraction over {n} draws: {frac:.4f}")
    assert abs(frac - 0.05) < 5 * np.sqrt(0.05 * 0.95 / n)
    assert all(np.array_equal(g, goal) for g in goals)
    goals[0][:] = 9.0  # a copy, not the sampler's own array
    assert s.goal[0] == 0.25
    # goal samples do not consume Algorithm 1's draws
    assert s.stats.draws_per_level == [50, 50]


def test_no_goal_no_goal_samples():
    s = _sampler(_exemplars(3), CountingValidity(), goal_bias=0.5, goal=None)
    assert all(k is not SampleKind.GOAL for _, k in _draw(s, 200))


@pytest.mark.parametrize("seed", range(3))
def test_stats_counters_are_consistent(seed):
    ex = _exemplars(4, seed)
    rng = np.random.default_rng(seed)
    mask = rng.random(10000) < 0.6
    it = iter(mask)
    s = _sampler(ex, lambda q: bool(next(it)), sigmas=(0.0, 0.1, 0.2, 0.4), m=10, goal_bias=0.05,
                 goal=ex[-1], seed=seed)
    n = 500
    out = _draw(s, n)
    st = s.stats
    kinds = [k for _, k in out]
    assert st.learned + st.uniform + st.goal == n
    assert st.learned == kinds.count(SampleKind.LEARNED) == sum(st.valid_per_level)
    assert st.uniform == kinds.count(SampleKind.UNIFORM)
    assert st.goal == kinds.count(SampleKind.GOAL)
    assert all(v <= d for v, d in zip(st.valid_per_level, st.draws_per_level))
    # learned samples come first, uniform only after the levels are done
    non_goal = [k for k in kinds if k is not SampleKind.GOAL]
    first_uniform = non_goal.index(SampleKind.UNIFORM)
    assert set(non_goal[first_uniform:]) == {SampleKind.UNIFORM}
    assert st.exhausted or st.fell_back
    d = st.as_dict()
    assert d["learned_samples"] == st.learned and d["samples_per_level"] == st.draws_per_level


def test_same_seed_same_samples():
    a = _sampler(_exemplars(3), CountingValidity(), goal_bias=0.05, goal=np.zeros(7), seed=11)
    b = _sampler(_exemplars(3), CountingValidity(), goal_bias=0.05, goal=np.zeros(7), seed=11)
    for (qa, ka), (qb, kb) in zip(_draw(a, 300), _draw(b, 300)):
        assert ka is kb
        np.testing.assert_array_equal(qa, qb)


def test_without_exemplars_it_is_uniform_with_the_same_bookkeeping():
    s = ExemplarSampler(None, LIMITS, CountingValidity(), SamplerSettings(goal_bias=0.1), np.random.default_rng(0),
                        goal=np.zeros(7))
    out = _draw(s, 300)
    assert {k for _, k in out} == {SampleKind.UNIFORM, SampleKind.GOAL}
    assert s.stats.exemplars == 0 and s.stats.learned == 0 and sum(s.stats.draws_per_level) == 0
    assert s.stats.uniform + s.stats.goal == 300


# ----------------------------------------------------------------------------- bad settings


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(sigmas=()),
        dict(sigmas=(0.1, 0.2)),  # sigma_0 must be 0
        dict(sigmas=(0.0, 0.2, 0.2)),  # strictly increasing
        dict(sigmas=(0.0, 0.3, 0.2)),
        dict(sigmas=(0.0, np.nan)),
        dict(sigmas=(0.0, np.inf)),
        dict(sigmas=(0.0, -0.1)),
        dict(samples_per_level=0),
        dict(samples_per_level=-3),
        dict(goal_bias=1.0),
        dict(goal_bias=-0.01),
    ],
)
def test_bad_settings_raise_sampler_error(kwargs):
    with pytest.raises(SamplerError):
        SamplerSettings(**kwargs)


@pytest.mark.parametrize(
    "ex",
    [np.zeros((0, 7)), np.zeros(7), np.zeros((2, 2, 2, 7)), np.full((3, 7), np.nan), np.array([[np.inf] * 7])],
    ids=["empty", "1d", "4d", "nan", "inf"],
)
def test_bad_exemplars_raise_sampler_error(ex):
    with pytest.raises(SamplerError):
        ExemplarSampler(ex, LIMITS, CountingValidity(), SamplerSettings(), np.random.default_rng(0))


def test_exemplars_with_the_wrong_dof_raise_sampler_error():
    with pytest.raises(SamplerError):
        ExemplarSampler(np.zeros((4, 6)), LIMITS, CountingValidity(), SamplerSettings(), np.random.default_rng(0))


def test_stats_reach_the_wire_with_the_chain_and_the_exemplars():
    """Every key of SamplerStats.as_dict is a declared field of the wire's SamplerStats (the pipeline spreads
    it there), and the exemplars come back as the caller's radians."""
    from ganplan_client.models import SamplerStats as WireStats

    st = SamplerStats(levels=3, exemplars=2, chain_nodes=5, chain_complete=True,
                      exemplar_states=[[0.1] * 7, [-0.25] * 7])
    d = st.as_dict()
    assert set(d) <= set(WireStats.model_fields)
    wire = WireStats.model_validate_json(WireStats(sampler="learned", **d).model_dump_json())
    assert wire.chain_nodes == 5 and wire.chain_complete is True
    assert wire.exemplar_states == [[0.1] * 7, [-0.25] * 7]
    assert WireStats(sampler="uniform", **SamplerStats(levels=3).as_dict()).exemplar_states is None


def test_first_level_starts_the_schedule_there():
    """first_level=1: no sigma_0 draw; the first m draws are level 1, and a level-1 without a valid draw falls back."""
    m = 4
    s = ExemplarSampler(_exemplars(2), LIMITS, lambda q: False, SamplerSettings(samples_per_level=m, goal_bias=0.0),
                        np.random.default_rng(0), first_level=1)
    kinds = [s.sample()[1] for _ in range(3)]
    assert s.stats.draws_per_level[0] == 0 and s.stats.draws_per_level[1] == m
    assert s.stats.fell_back and kinds == [SampleKind.UNIFORM] * 3
    with pytest.raises(SamplerError):
        ExemplarSampler(_exemplars(2), LIMITS, lambda q: True, SamplerSettings(), np.random.default_rng(0),
                        first_level=SamplerSettings().levels)


# ----------------------------------------------------------------------------- batched SampleFree(U)


def test_batched_uniform_hands_out_only_states_the_batch_checker_called_valid():
    """With ``check_many`` the uniform draws are checked a batch at a time: every state handed out was in a
    batch and was called valid there, each at most once, and a seed reproduces the stream."""
    blocked = lambda q: q[0] > 0.0  # noqa: E731 - about half of C is blocked
    batches: list[np.ndarray] = []

    def check_many(qs):
        batches.append(np.array(qs))
        return np.array([not blocked(q) for q in qs])

    def make(seed):
        return ExemplarSampler(None, LIMITS, CountingValidity(blocked), SamplerSettings(goal_bias=0.0, uniform_batch=8),
                               np.random.default_rng(seed), check_many=check_many)

    s = make(4)
    out = [s.sample()[0] for _ in range(200)]
    assert all(not blocked(q) for q in out)
    assert len(batches) < 200 / 2  # several valid states per call
    seen = np.concatenate(batches)
    for q in out:
        assert np.any(np.all(seen == q, axis=1))
    assert len(np.unique(np.round(out, 12), axis=0)) == len(out)
    batches.clear()
    again = make(4)
    np.testing.assert_array_equal(np.array(out), np.array([again.sample()[0] for _ in range(200)]))


def _sampler_in_blocked_space(settings: SamplerSettings) -> tuple[ExemplarSampler, list[int]]:
    """A uniform sampler whose every draw is invalid, and the sizes of the batches it checks (filled as it runs)."""
    calls: list[int] = []

    def check_many(qs):
        calls.append(len(qs))
        return np.zeros(len(qs), bool)

    return ExemplarSampler(None, LIMITS, CountingValidity(), settings, np.random.default_rng(0),
                           check_many=check_many), calls


def test_batched_uniform_gives_up_after_uniform_tries_draws():
    s, calls = _sampler_in_blocked_space(
        SamplerSettings(goal_bias=0.0, uniform_tries=20, uniform_batch=8, uniform_batch_max=8))
    q, kind = s.sample()
    assert kind is SampleKind.UNIFORM and q.shape == (7,)
    assert calls == [8, 8, 8]  # 20 draws, then the last one is returned for the planner to reject
    # it is the stream's 20th draw, and the next sample goes on from the 21st (4 of them already checked)
    stream = np.random.default_rng(0).uniform(LIMITS[:, 0], LIMITS[:, 1], size=(48, 7))
    np.testing.assert_array_equal(q, stream[19])
    np.testing.assert_array_equal(s.sample()[0], stream[39])
    assert calls == [8, 8, 8, 8, 8]


def test_batched_uniform_hands_out_the_states_draws_one_at_a_time_would():
    """SampleFree(U) over batches gives the samples of the same stream checked draw by draw: each valid draw in
    order, and after uniform_tries invalid draws in a row the last of them."""
    blocked = lambda q: q[0] > -1.0  # noqa: E731 - most of C is blocked: runs of 3 invalid draws are common
    stream = np.random.default_rng(5).uniform(LIMITS[:, 0], LIMITS[:, 1], size=(4000, 7))
    expected, misses = [], 0
    for q in stream:
        if not blocked(q):
            misses = 0
            expected.append(q)
        else:
            misses += 1
            if misses == 3:
                misses = 0
                expected.append(q)
    for batch in (1, 5, 64):
        s = ExemplarSampler(None, LIMITS, CountingValidity(blocked),
                            SamplerSettings(goal_bias=0.0, uniform_tries=3, uniform_batch=batch),
                            np.random.default_rng(5), check_many=lambda qs: np.array([not blocked(q) for q in qs]))
        got = [s.sample()[0] for _ in range(300)]
        np.testing.assert_array_equal(np.array(got), np.array(expected[:300]))
    with pytest.raises(SamplerError):
        SamplerSettings(uniform_batch=0)
    with pytest.raises(SamplerError):
        SamplerSettings(uniform_batch=16, uniform_batch_max=8)


def test_batched_uniform_batches_double_up_to_the_cap():
    """Each call checks twice the draws of the one before, up to uniform_batch_max: a short plan checks few draws
    it never uses, a long one hands the collision tests batches large enough to share among threads."""
    s, calls = _sampler_in_blocked_space(
        SamplerSettings(goal_bias=0.0, uniform_tries=1000, uniform_batch=4, uniform_batch_max=32))
    s.sample()  # 1000 invalid draws
    assert calls[:5] == [4, 8, 16, 32, 32]
    assert set(calls[3:]) == {32} and sum(calls) >= 1000 > sum(calls[:-1])
