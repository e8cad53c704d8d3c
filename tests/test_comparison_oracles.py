"""Tests of the oracles that answer comparisons (arl_wrappers.comparison_oracle, oracle)."""

from __future__ import annotations

import inspect
import math
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from scipy import stats

import arl_wrappers as arl
from arl_wrappers._validation import check_labels
from arl_wrappers.comparison_oracle import BoltzmannOracle, PreferenceTeacher, bpref_teacher
from arl_wrappers.episode import Episode, Trajectory
from arl_wrappers.errors import ARLError, ConfigurationError, ValueRangeError
from arl_wrappers.oracle import (
    BiasedRater,
    ComparisonOracle,
    ConsoleOracle,
    MistakeRater,
    MyopicRater,
    NoisyOracle,
    Oracle,
    QuantizedRater,
    SkippingRater,
    can_compare,
    rater_name,
)

N_DRAWS = 20_000


def first(ep: Episode) -> float:
    """The return of an episode in these tests: its first outcome entry."""
    return float(ep.outcome[0])


def ep(value: float, episode_id: str | None = None) -> Episode:
    return Episode(outcome=[value], episode_id=episode_id)


def traj(rewards: list[float], episode_id: str = "t") -> Episode:
    return Episode(outcome=[0.0], episode_id=episode_id, trajectory=Trajectory(rewards=rewards))


def answers(oracle: Any, a: Episode, b: Episode, n: int = N_DRAWS) -> list[float | None]:
    return [oracle.compare(a, b) for _ in range(n)]


def assert_rate(labels: list[float | None], p: float, what: str = "P(a > b)") -> None:
    """Labels are 0/1 and their mean is ``p`` within 5 binomial standard errors."""
    arr = check_labels(labels)  # every answer is a valid label (no None, no 0.5 here)
    assert set(np.unique(arr)) <= {0.0, 1.0}
    se = math.sqrt(p * (1 - p) / arr.size)
    assert abs(arr.mean() - p) < 5 * se, f"{what}: empirical {arr.mean():.4f}, expected {p:.4f}"


def logistic(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


# ------------------------------------------------------------------ protocol, exports


def test_comparison_protocol_and_can_compare() -> None:
    class Mine:
        def compare(self, a: Episode, b: Episode) -> float | None:
            return 0.5

    class NotCallable:
        compare = None

    comparers = [
        Mine(),
        NoisyOracle(first),
        MyopicRater(),
        PreferenceTeacher(first),
        BoltzmannOracle(first),
        bpref_teacher("oracle", first),
    ]
    for oracle in comparers:
        assert can_compare(oracle), oracle
        assert isinstance(oracle, ComparisonOracle), oracle
    for oracle in (ConsoleOracle(), NotCallable(), object(), None):
        assert not can_compare(oracle), oracle
    assert not isinstance(ConsoleOracle(), ComparisonOracle)
    # the teachers only compare; the simulated raters do both
    assert not isinstance(BoltzmannOracle(first), Oracle)
    assert isinstance(NoisyOracle(first), Oracle)


def test_public_names_and_published_signature() -> None:
    assert arl.BoltzmannOracle is BoltzmannOracle
    assert arl.PreferenceTeacher is PreferenceTeacher
    assert arl.bpref_teacher is bpref_teacher
    assert arl.ComparisonOracle is ComparisonOracle
    assert arl.can_compare is can_compare
    for name in ("BoltzmannOracle", "PreferenceTeacher", "bpref_teacher", "can_compare"):
        assert name in arl.__all__
    params = inspect.signature(BoltzmannOracle).parameters
    assert list(params) == ["reward_fn", "temperature", "seed"]
    assert params["temperature"].default == 1.0 and params["seed"].default is None


def test_names_and_repr() -> None:
    assert (
        repr(BoltzmannOracle(first, 2.0))
        == "BoltzmannOracle(name='BoltzmannOracle', temperature=2.0)"
    )
    teacher = PreferenceTeacher(first, beta=1.0, eps_mistake=0.1, name="t1")
    assert repr(teacher) == (
        "PreferenceTeacher(name='t1', beta=1.0, gamma=1.0, eps_mistake=0.1, "
        "skip_threshold=None, equal_threshold=0.0)"
    )
    assert rater_name(BoltzmannOracle(first)) == "BoltzmannOracle"
    assert rater_name(PreferenceTeacher(first)) == "PreferenceTeacher"
    assert rater_name(bpref_teacher("mistake", first)) == "bpref-mistake"
    assert rater_name(bpref_teacher("mistake", first, name="alice")) == "alice"


# ------------------------------------------------------------------ BoltzmannOracle


@pytest.mark.parametrize("temperature", [0.5, 1.0, 3.0])
@pytest.mark.parametrize("gap", [-2.0, 0.7, 2.5])
def test_boltzmann_matches_logistic(temperature: float, gap: float) -> None:
    oracle = BoltzmannOracle(first, temperature=temperature, seed=17)
    p = logistic(gap / temperature)
    assert oracle.preference_probability(1.0 + gap, 1.0) == pytest.approx(p, rel=1e-12)
    assert_rate(answers(oracle, ep(1.0 + gap), ep(1.0)), p)


def test_boltzmann_tie_is_a_fair_coin_for_positive_temperature() -> None:
    assert_rate(answers(BoltzmannOracle(first, temperature=0.1, seed=3), ep(4.0), ep(4.0)), 0.5)


def test_boltzmann_temperature_zero_is_a_perfect_teacher() -> None:
    oracle = BoltzmannOracle(first, temperature=0.0, seed=5)
    state = oracle.rng.bit_generator.state
    assert set(answers(oracle, ep(1.0 + 1e-12), ep(1.0), 200)) == {1.0}
    assert set(answers(oracle, ep(-3.0), ep(-2.0), 200)) == {0.0}
    assert set(answers(oracle, ep(2.0), ep(2.0), 200)) == {0.5}
    assert oracle.rng.bit_generator.state == state  # a deterministic teacher draws nothing
    assert math.isinf(oracle.beta)


def test_boltzmann_is_the_teacher_with_beta_one_over_temperature() -> None:
    pairs = [(ep(float(x)), ep(0.0)) for x in np.linspace(-3, 3, 50)]
    boltzmann = BoltzmannOracle(first, temperature=2.0, seed=9)
    teacher = PreferenceTeacher(first, beta=0.5, seed=9)
    for _ in range(20):
        assert [boltzmann.compare(a, b) for a, b in pairs] == [
            teacher.compare(a, b) for a, b in pairs
        ]


def test_boltzmann_huge_gaps_no_overflow() -> None:
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        tiny = BoltzmannOracle(first, temperature=1e-300, seed=0)
        big, small = ep(1e308), ep(-1e308)  # r_a - r_b overflows to inf
        assert set(answers(tiny, big, small, 100)) == {1.0}
        assert set(answers(tiny, small, big, 100)) == {0.0}
        assert set(answers(tiny, ep(1.0), ep(0.0), 100)) == {1.0}  # gap / T = 1e300
        unit = BoltzmannOracle(first, temperature=1.0, seed=0)
        assert unit.preference_probability(1e308, -1e308) == 1.0
        assert unit.preference_probability(-1e308, 1e308) == 0.0
        assert unit.preference_probability(-800.0, 0.0) == pytest.approx(math.exp(-800.0))
        # the lower tail keeps its relative precision
        assert unit.preference_probability(-40.0, 0.0) == pytest.approx(
            math.exp(-40.0) / (1 + math.exp(-40.0)), rel=1e-12
        )


def test_same_seed_same_answers_different_seed_different() -> None:
    pairs = [(ep(float(x)), ep(0.0)) for x in np.linspace(-2, 2, 200)]

    def run(oracle: Any) -> list[float | None]:
        return [oracle.compare(a, b) for a, b in pairs]

    for make in (
        lambda s: BoltzmannOracle(first, temperature=1.0, seed=s),
        lambda s: NoisyOracle(first, noise_std=1.0, seed=s),
        lambda s: PreferenceTeacher(first, beta=1.0, eps_mistake=0.2, seed=s),
    ):
        assert run(make(123)) == run(make(123))
        assert run(make(123)) != run(make(124))
        # a Generator is used as is
        assert run(make(np.random.default_rng(5))) == run(make(5))


# ------------------------------------------------------------------ SimulatedRater.compare


@pytest.mark.parametrize("noise_std", [0.5, 2.0])
@pytest.mark.parametrize("gap", [0.0, 0.5, -1.0, 1.5])
def test_noisy_oracle_compare_is_thurstone(noise_std: float, gap: float) -> None:
    oracle = NoisyOracle(first, noise_std=noise_std, seed=21)
    p = float(stats.norm.cdf(gap / (math.sqrt(2.0) * noise_std)))
    assert_rate(answers(oracle, ep(gap), ep(0.0)), p)


def test_rater_compare_uses_the_rating_stream() -> None:
    episodes = [ep(float(x), f"e{i}") for i, x in enumerate(np.linspace(-1, 1, 40))]
    comparer = NoisyOracle(first, noise_std=0.3, seed=8)
    twin = NoisyOracle(first, noise_std=0.3, seed=8)
    for a, b in zip(episodes, episodes[::-1], strict=True):
        ra, rb = twin.rate(a), twin.rate(b)
        assert ra is not None and rb is not None
        assert comparer.compare(a, b) == (1.0 if ra > rb else 0.0)
    # ratings after comparisons continue the same stream
    assert comparer.rate(episodes[0]) == twin.rate(episodes[0])
    # and the rating stream itself is the one it always was
    assert round(NoisyOracle(lambda e: 100.0, noise_std=20.0, seed=0).rate(ep(0.0)), 3) == 102.515


def test_noiseless_rater_compare_is_exact() -> None:
    oracle = NoisyOracle(first, noise_std=0.0)
    assert oracle.compare(ep(2.0), ep(1.0)) == 1.0
    assert oracle.compare(ep(1.0), ep(2.0)) == 0.0
    assert oracle.compare(ep(1.5), ep(1.5)) == 0.5


def test_imperfect_raters_compare() -> None:
    # skipping: None as soon as one of the two is not rated
    skipper = SkippingRater(first, skip_below=0.0, noise_std=0.0)
    assert skipper.compare(ep(-0.1), ep(1.0)) is None
    assert skipper.compare(ep(1.0), ep(-0.1)) is None
    assert skipper.compare(ep(0.0), ep(1.0)) == 0.0
    # quantized ratings that round to the same level are equal
    stars = QuantizedRater(first, levels=5, rating_range=(1, 5))
    assert stars.compare(ep(3.2), ep(2.9)) == 0.5
    assert stars.compare(ep(3.6), ep(2.9)) == 1.0
    # a negative scale inverts the order
    assert BiasedRater(first, scale=-2.0, offset=1.0).compare(ep(2.0), ep(1.0)) == 0.0
    # a mirror mistake on both ratings inverts the order
    mirror = MistakeRater(first, 1.0, (0.0, 10.0), mode="mirror")
    assert mirror.compare(ep(7.0), ep(4.0)) == 0.0
    # myopic: the same total earned late beats earned early
    myopic = MyopicRater(gamma=0.5)
    assert myopic.compare(traj([0, 0, 4.0]), traj([4.0, 0, 0])) == 1.0


# ------------------------------------------------------------------ PreferenceTeacher


@pytest.mark.parametrize("eps", [0.1, 0.3])
def test_mistake_rate(eps: float) -> None:
    teacher = PreferenceTeacher(first, eps_mistake=eps, seed=31)
    labels = answers(teacher, ep(1.0), ep(0.0))  # the right answer is 1.0
    wrong = 1.0 - check_labels(labels)  # None (a skip) would be refused here
    assert_rate(wrong.tolist(), eps, "mistake rate")


def test_bpref_mistake_preset_rate() -> None:
    labels = answers(bpref_teacher("mistake", first, seed=2), ep(0.0), ep(1.0))
    assert_rate(labels, 0.1, "mistake rate")


def test_stochastic_teacher_with_mistakes_closed_form() -> None:
    beta, eps, gap = 1.5, 0.2, 0.8
    s = logistic(beta * gap)
    teacher = PreferenceTeacher(first, beta=beta, eps_mistake=eps, seed=4)
    assert_rate(answers(teacher, ep(gap), ep(0.0)), (1 - eps) * s + eps * (1 - s))
    assert_rate(
        answers(bpref_teacher("stochastic", first, seed=6), ep(gap), ep(0.0)), logistic(gap)
    )


def test_skip_threshold_is_exact() -> None:
    teacher = PreferenceTeacher(first, skip_threshold=1.0, seed=0)
    assert teacher.compare(ep(0.999), ep(0.5)) is None
    assert teacher.compare(ep(-5.0), ep(0.999)) is None
    # as B-Pref, a pair is kept only when its larger return exceeds the threshold
    assert teacher.compare(ep(1.0), ep(0.5)) is None
    assert teacher.compare(ep(1.0), ep(1.0)) is None
    assert teacher.compare(ep(1.0000001), ep(0.5)) == 1.0
    assert teacher.compare(ep(0.5), ep(2.0)) == 0.0
    preset = bpref_teacher("skip", first, skip_threshold=-1.0)
    assert preset.compare(ep(-1.5), ep(-1.25)) is None
    assert preset.compare(ep(-1.5), ep(-1.0)) is None
    assert preset.compare(ep(-1.5), ep(-0.5)) == 0.0


def test_equal_threshold_is_exact_and_never_flipped() -> None:
    teacher = PreferenceTeacher(first, equal_threshold=0.5)
    assert teacher.compare(ep(2.0), ep(1.75)) == 0.5
    assert teacher.compare(ep(1.5), ep(2.0)) == 0.0  # a gap of exactly 0.5 is not equal
    assert teacher.compare(ep(2.0), ep(1.5)) == 1.0
    always_wrong = PreferenceTeacher(first, beta=1.0, eps_mistake=1.0, equal_threshold=0.5, seed=0)
    assert set(answers(always_wrong, ep(2.0), ep(1.75), 200)) == {0.5}
    assert set(answers(always_wrong, ep(100.0), ep(0.0), 200)) == {0.0}  # σ(100) = 1, flipped
    preset = bpref_teacher("equal", first, equal_threshold=0.25)
    assert preset.compare(ep(1.0), ep(1.2)) == 0.5
    assert preset.compare(ep(1.0), ep(1.25)) == 0.0


def test_myopic_returns_match_hand_sum() -> None:
    rng = np.random.default_rng(12)
    teacher = PreferenceTeacher(gamma=0.9)
    for k in range(20):
        r = rng.normal(size=int(rng.integers(1, 40)))
        plain, myopic = teacher.returns(traj(r.tolist(), f"r{k}"))
        want = sum(0.9 ** (len(r) - 1 - t) * r[t] for t in range(len(r)))
        assert myopic == pytest.approx(want, rel=1e-12)
        assert plain == pytest.approx(float(np.sum(r)), rel=1e-12)
    # hand-computed: 0.9^2 * 1 + 0.9 * 2 + 3
    assert teacher.returns(traj([1.0, 2.0, 3.0])) == pytest.approx((6.0, 5.61), rel=1e-12)
    via_fn = PreferenceTeacher(gamma=0.5, step_reward_fn=lambda e: e.outcome)
    assert via_fn.returns(Episode(outcome=[3.0, 1.0])) == pytest.approx((4.0, 2.5))


def test_myopic_teacher_prefers_late_reward() -> None:
    late, early = traj([0.0, 0.0, 0.0, 5.0], "late"), traj([5.5, 0.0, 0.0, 0.0], "early")
    assert bpref_teacher("oracle").compare(late, early) == 0.0  # plain: 5 < 5.5
    assert bpref_teacher("myopic").compare(late, early) == 1.0  # myopic: 5 > 5.5 * 0.9^3
    # stochastic and myopic: the preference is σ(β (R_γa − R_γb))
    teacher = PreferenceTeacher(beta=2.0, gamma=0.9, seed=14)
    p = logistic(2.0 * (5.0 - 5.5 * 0.9**3))
    assert_rate(answers(teacher, late, early), p)


def test_thresholds_use_plain_returns_with_gamma() -> None:
    # plain returns 5 and 1; myopic ones 1.25 and 1
    a, b = traj([5.0, 0.0, 0.0], "a"), traj([0.0, 0.0, 1.0], "b")
    assert PreferenceTeacher(gamma=0.5, skip_threshold=2.0).compare(a, b) == 1.0
    assert PreferenceTeacher(gamma=0.5, skip_threshold=5.5).compare(a, b) is None
    assert PreferenceTeacher(gamma=0.5, equal_threshold=1.0).compare(a, b) == 1.0


def test_plain_return_from_trajectory_without_reward_fn() -> None:
    teacher = PreferenceTeacher()
    assert teacher.compare(traj([1.0, 2.0]), traj([2.5])) == 1.0
    assert teacher.compare(traj([1.0, 1.5]), traj([2.5])) == 0.5


# ------------------------------------------------------------------ bad arguments


@pytest.mark.parametrize(
    ("make", "error", "name"),
    [
        (lambda: PreferenceTeacher(3), ConfigurationError, "reward_fn"),
        (lambda: PreferenceTeacher(step_reward_fn="r"), ConfigurationError, "step_reward_fn"),
        (
            lambda: PreferenceTeacher(first, step_reward_fn=first),
            ConfigurationError,
            "step_reward_fn",
        ),
        (lambda: PreferenceTeacher(first, beta=0.0), ValueRangeError, "beta"),
        (lambda: PreferenceTeacher(first, beta=-1.0), ValueRangeError, "beta"),
        (lambda: PreferenceTeacher(first, beta=math.nan), ValueRangeError, "beta"),
        (lambda: PreferenceTeacher(first, beta=-math.inf), ValueRangeError, "beta"),
        (lambda: PreferenceTeacher(first, beta=None), ValueRangeError, "beta"),
        (lambda: PreferenceTeacher(gamma=0.0), ValueRangeError, "gamma"),
        (lambda: PreferenceTeacher(gamma=1.5), ValueRangeError, "gamma"),
        (lambda: PreferenceTeacher(gamma=math.nan), ValueRangeError, "gamma"),
        (lambda: PreferenceTeacher(first, gamma=0.9), ConfigurationError, "gamma"),
        (lambda: PreferenceTeacher(first, eps_mistake=-0.1), ValueRangeError, "eps_mistake"),
        (lambda: PreferenceTeacher(first, eps_mistake=1.1), ValueRangeError, "eps_mistake"),
        (lambda: PreferenceTeacher(first, eps_mistake=math.nan), ValueRangeError, "eps_mistake"),
        (
            lambda: PreferenceTeacher(first, skip_threshold=math.inf),
            ValueRangeError,
            "skip_threshold",
        ),
        (lambda: PreferenceTeacher(first, skip_threshold="x"), ValueRangeError, "skip_threshold"),
        (
            lambda: PreferenceTeacher(first, equal_threshold=-0.1),
            ValueRangeError,
            "equal_threshold",
        ),
        (
            lambda: PreferenceTeacher(first, equal_threshold=math.inf),
            ValueRangeError,
            "equal_threshold",
        ),
        (lambda: PreferenceTeacher(first, seed="s"), ConfigurationError, "seed"),
        (lambda: PreferenceTeacher(first, name=3), ConfigurationError, "name"),
        (lambda: PreferenceTeacher(first, name=""), ConfigurationError, "name"),
        (lambda: BoltzmannOracle(None), ConfigurationError, "reward_fn"),
        (lambda: BoltzmannOracle(1.0), ConfigurationError, "reward_fn"),
        (lambda: BoltzmannOracle(first, -0.5), ValueRangeError, "temperature"),
        (lambda: BoltzmannOracle(first, math.inf), ValueRangeError, "temperature"),
        (lambda: BoltzmannOracle(first, math.nan), ValueRangeError, "temperature"),
        (lambda: BoltzmannOracle(first, "hot"), ValueRangeError, "temperature"),
        (lambda: BoltzmannOracle(first, 1.0, seed=1.5), ConfigurationError, "seed"),
        (lambda: bpref_teacher("nope", first), ConfigurationError, "kind"),
        (lambda: bpref_teacher(None, first), ConfigurationError, "kind"),
        (lambda: bpref_teacher("skip", first), ConfigurationError, "skip_threshold"),
        (lambda: bpref_teacher("equal", first), ConfigurationError, "equal_threshold"),
        (
            lambda: bpref_teacher("oracle", first, skip_threshold=1.0),
            ConfigurationError,
            "skip_threshold",
        ),
        (
            lambda: bpref_teacher("skip", first, skip_threshold=1.0, equal_threshold=0.1),
            ConfigurationError,
            "equal_threshold",
        ),
        (lambda: bpref_teacher("myopic", first), ConfigurationError, "gamma"),
        (
            lambda: bpref_teacher("equal", first, equal_threshold=-1.0),
            ValueRangeError,
            "equal_threshold",
        ),
    ],
)
def test_bad_arguments_raise_naming_them(make: Callable[[], Any], error: type, name: str) -> None:
    assert issubclass(error, ARLError)
    with pytest.raises(error, match=f"^{name}:"):
        make()


@pytest.mark.parametrize("bad", [math.nan, math.inf, "high", [1.0, 2.0], None])
def test_reward_fn_must_return_a_finite_number(bad: object) -> None:
    for oracle in (BoltzmannOracle(lambda e: bad), PreferenceTeacher(lambda e: bad)):
        with pytest.raises(ValueRangeError, match="^reward_fn:"):
            oracle.compare(ep(0.0), ep(1.0))
    with pytest.raises(ValueRangeError, match="^reward_fn:"):
        NoisyOracle(lambda e: bad).compare(ep(0.0), ep(1.0))


def test_per_step_reward_errors() -> None:
    with pytest.raises(ValueRangeError, match="^episode:.*PreferenceTeacher.*no trajectory"):
        PreferenceTeacher(gamma=0.9).compare(ep(0.0), ep(1.0))
    with pytest.raises(ValueRangeError, match="^episode:.*no steps"):
        PreferenceTeacher().compare(traj([]), traj([1.0]))
    with pytest.raises(ValueRangeError, match="^step rewards:"):
        PreferenceTeacher().compare(traj([1.0, math.nan]), traj([1.0]))


# --------------------------------------------------------- audit AH (session 20)
@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_finite_step_rewards_whose_return_overflows_are_refused(gamma: float) -> None:
    # the sum was inf: P(a > b) nan, and the answer always 0.0 whichever order
    teacher = PreferenceTeacher(beta=1.0, gamma=gamma, seed=0)
    big, other = traj([1e308, 1e308], "big"), traj([1e308, 9e307], "other")
    for a, b in ((big, other), (other, big)):
        with pytest.raises(ValueRangeError, match=r"^step rewards: .* overflows"):
            teacher.compare(a, b)
    with pytest.raises(ValueRangeError, match=r"^step rewards: .* overflows"):
        MyopicRater(gamma=gamma).rate(big)
    with pytest.raises(ValueRangeError, match=r"^scale: .* overflows"):
        BiasedRater(first, scale=1e300).rate(ep(1e10))
    assert teacher.compare(traj([1.0, 2.0], "a"), traj([0.5], "b")) in (0.0, 1.0)


def test_a_nested_panel_may_not_repeat_a_name() -> None:
    from arl_wrappers.oracle import RaterPanel

    inner = RaterPanel([NoisyOracle(first, 1.0, name="alice"), NoisyOracle(first, 1.0, name="bob")])
    with pytest.raises(ConfigurationError, match=r"^raters: expected distinct names"):
        RaterPanel([inner, NoisyOracle(first, 50.0, name="alice")])
    RaterPanel([inner, NoisyOracle(first, 50.0, name="carol")])  # distinct: accepted


@pytest.mark.parametrize("bits", ["Philox", "SFC64", "PCG64", "MT19937"])
def test_an_oracles_generator_state_round_trips_for_every_bit_generator(bits: str) -> None:
    # a uint64 word >= 2**63 came back as a float64 and the state was refused
    rng = np.random.Generator(getattr(np.random, bits)(12345))
    rater = NoisyOracle(first, 20.0, seed=rng)
    rater.rate(ep(0.0))
    state = rater.resume_state()
    twin = NoisyOracle(first, 20.0, seed=np.random.Generator(getattr(np.random, bits)(7)))
    twin.load_resume_state(state)
    assert [twin.rate(ep(0.0)) for _ in range(5)] == [rater.rate(ep(0.0)) for _ in range(5)]
