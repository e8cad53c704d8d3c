"""Audit J: scalar, flag, int and seed arguments, REPS weights and ``Acquisition.score``.

Each test fails on the code before the fix (the audit's repro) and passes after it:
strings, bools and complex numbers are no numbers (D1), flags are True/False (D2), ints
are ints (D3), acquisition seeds are checked (D4), REPS weights survive a reward range
that overflows float64 (D5), ``reset(seed=...)`` refuses what Gymnasium refuses (D8),
``score`` names ``model``/``policy_update`` (D9), and GP-Hedge names ``portfolio`` (D11).
Valid but unusual inputs (NumPy scalars, 0-d arrays and tensors) keep working, with the
same numbers as the plain Python values.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import arl_wrappers as arl
from arl_wrappers import acquisition as acq
from arl_wrappers._validation import check_finite_scalar, check_positive, check_probability
from arl_wrappers.comparison_oracle import PreferenceTeacher
from arl_wrappers.errors import ConfigurationError, ValueRangeError
from arl_wrappers.oracle import MyopicRater
from arl_wrappers.policy_search import reps_log_weights, reps_weights


def _names(exc: BaseException, argument: str) -> bool:
    """Whether the message starts with the argument's name (the project's convention)."""
    return str(exc).startswith(f"{argument}:")


@pytest.fixture(scope="module")
def model() -> arl.GPRewardModel:
    m = arl.GPRewardModel(2, standardize=False, scale_outcomes=False)
    m.add(np.array([[0.0, 0.0], [1.0, 0.5], [0.3, 0.9]]), np.array([1.0, 2.0, 0.5]))
    m.set_hyperparameters(lengthscale=0.7, outputscale=1.5, noise=0.1)
    return m


@pytest.fixture(scope="module")
def cand() -> torch.Tensor:
    return torch.as_tensor(np.random.default_rng(0).normal(size=(6, 2)))


# ----------------------------------------------------------------------------- D1

NOT_REAL = [
    "0.5",
    b"0.5",
    True,
    np.bool_(True),
    torch.tensor(True),
    0.5 + 2j,
    np.complex128(0.5 + 2j),
    torch.tensor(0.5 + 2j),
    np.array("0.5"),
    np.array(True),
]
NOT_REAL_IDS = [
    "str",
    "bytes",
    "bool",
    "np-bool",
    "torch-bool",
    "complex",
    "np-complex",
    "torch-complex",
    "0d-str-array",
    "0d-bool-array",
]


@pytest.mark.parametrize("value", NOT_REAL, ids=NOT_REAL_IDS)
def test_check_finite_scalar_refuses_what_is_no_real_number(value: Any) -> None:
    for check in (check_finite_scalar, check_positive, check_probability):
        with pytest.raises(ValueRangeError) as info:
            check(value, "kappa")
        assert _names(info.value, "kappa")


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (0.5, 0.5),
        (2, 2.0),
        (np.float32(0.25), float(np.float32(0.25))),
        (np.float64(0.5), 0.5),
        (np.int64(3), 3.0),
        (np.uint8(4), 4.0),
        (np.array(0.5), 0.5),
        (np.array(3, dtype=np.int32), 3.0),
        (torch.tensor(0.5, dtype=torch.float64), 0.5),
        (torch.tensor(0.25, dtype=torch.float32), 0.25),
        (torch.tensor(3), 3.0),
    ],
    ids=lambda v: type(v).__name__,
)
def test_check_finite_scalar_keeps_real_numbers(value: Any, expected: float) -> None:
    out = check_finite_scalar(value, "x")
    assert type(out) is float and out == expected


@pytest.mark.parametrize(
    ("build", "argument"),
    [
        (lambda v: arl.NoisyOracle(lambda e: 0.0, noise_std=v), "noise_std"),
        (lambda v: arl.BoltzmannOracle(lambda e: 0.0, temperature=v), "temperature"),
        (lambda v: acq.EPD(kappa=v), "kappa"),
        (lambda v: acq.PI(xi=v), "xi"),
        (lambda v: acq.UCB(delta=v), "delta"),
        (lambda v: acq.Hedge(eta=v), "eta"),
        (lambda v: arl.GPRewardModel(2, noise_floor=v), "noise_floor"),
        (lambda v: arl.GPRewardModel(2, comparison_noise=v), "comparison_noise"),
        (lambda v: arl.Episode([0.0], true_return=v), "true_return"),
        (lambda v: PreferenceTeacher(lambda e: 0.0, beta=v), "beta"),
    ],
    ids=lambda b: b if isinstance(b, str) else "",
)
@pytest.mark.parametrize(
    "value",
    ["0.5", True, np.complex128(0.5 + 2j), torch.tensor(True)],
    ids=["str", "bool", "complex", "torch-bool"],
)
def test_scalar_arguments_refuse_strings_bools_complex(
    build: Callable[[Any], Any], argument: str, value: Any
) -> None:
    with pytest.raises(ValueRangeError) as info:
        build(value)
    assert _names(info.value, argument)


def test_store_rating_refuses_strings_and_bools() -> None:
    store = arl.RatingStore(":memory:")
    for value in ("7", True):
        with pytest.raises(ValueRangeError, match=r"^rating:"):
            store.add([0.0], value, episode_id="a")
    assert store.add([0.0], np.float32(7.0), episode_id="a").rating == 7.0


def test_unusual_real_scalars_give_the_same_acquisitions(model, cand) -> None:
    plain = acq.EPD(kappa=0.25, epsilon=0.5)
    for kappa in (np.float32(0.25), np.array(0.25), torch.tensor(0.25, dtype=torch.float64)):
        got = acq.EPD(kappa=kappa, epsilon=np.float64(0.5))
        assert got.kappa == plain.kappa == 0.25
    assert torch.equal(
        acq.EPD(epsilon=np.float32(0.5)).score(model, cand), acq.EPD(epsilon=0.5).score(model, cand)
    )
    assert acq.PI(xi=torch.tensor(0.01, dtype=torch.float64)).xi == acq.PI(xi=0.01).xi


# ----------------------------------------------------------------------------- D2


@pytest.mark.parametrize("value", ["False", "no", 0, 1, None, [True]])
@pytest.mark.parametrize(
    ("build", "argument"),
    [
        (lambda v: acq.EPD(remove_human_noise=v), "remove_human_noise"),
        (
            lambda v: arl.NoisyOracle(lambda e: 5.0, rating_range=(0, 1), clip=v),
            "clip",
        ),
        (lambda v: MyopicRater(noise_std=0.0, gamma=0.9, normalize=v), "normalize"),
        (
            lambda v: arl.FlatStepFeatures(
                gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (1,)), next_observation=v
            ),
            "next_observation",
        ),
    ],
    ids=["remove_human_noise", "clip", "normalize", "next_observation"],
)
def test_flags_are_true_or_false(build: Callable[[Any], Any], argument: str, value: Any) -> None:
    with pytest.raises(ConfigurationError) as info:
        build(value)
    assert _names(info.value, argument)


def test_flags_keep_bools_and_numpy_bools() -> None:
    assert acq.EPD(remove_human_noise=np.bool_(True)).remove_human_noise is True
    assert acq.EPD(remove_human_noise=False).remove_human_noise is False
    oracle = arl.NoisyOracle(lambda e: 5.0, 0.0, rating_range=(0, 1), clip=np.bool_(True))
    assert oracle.clip is True and oracle.rate(arl.Episode([0.0])) == 1.0
    assert arl.NoisyOracle(lambda e: 5.0, 0.0, rating_range=(0, 1)).rate(arl.Episode([0.0])) == 5.0
    assert MyopicRater(normalize=True).normalize is True
    obs, act = gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (1,))
    assert arl.FlatStepFeatures(obs, act, next_observation=True).dim == 7
    assert arl.FlatStepFeatures(obs, act, next_observation=False).dim == 4


# ----------------------------------------------------------------------------- D3


@pytest.mark.parametrize("argument", ["n_samples", "max_elements"])
@pytest.mark.parametrize("value", [True, False, 2.0, "3", 0])
def test_epd_ints_refuse_bools_floats_strings(argument: str, value: Any) -> None:
    with pytest.raises(ConfigurationError) as info:
        acq.EPD(strategy="mc", **{argument: value})
    assert _names(info.value, argument)


def test_epd_ints_accept_numpy_ints(model, cand) -> None:
    got = acq.EPD(strategy="mc", n_samples=np.int64(10), max_elements=np.int32(2 * 40 * 3))
    assert got.n_samples == 10 and type(got.n_samples) is int
    plain = acq.EPD(strategy="mc", n_samples=10, max_elements=2 * 40 * 3)
    assert torch.equal(got.score(model, cand), plain.score(model, cand))


# ----------------------------------------------------------------------------- D4

SEEDED = [
    ("EPD", lambda s: acq.EPD(strategy="mc", seed=s)),
    ("Random", lambda s: acq.Random(seed=s)),
    ("Hedge", lambda s: acq.Hedge(seed=s)),
]


@pytest.mark.parametrize(
    "seed",
    [2.5, "3", True, np.bool_(False), -1, 2**32, 10**30, np.float64(3.0), 3 + 0j],
    ids=repr,
)
@pytest.mark.parametrize("build", [b for _, b in SEEDED], ids=[n for n, _ in SEEDED])
def test_acquisition_seeds_are_checked(build: Callable[[Any], Any], seed: Any) -> None:
    with pytest.raises(ConfigurationError) as info:
        build(seed)
    assert _names(info.value, "seed")


def test_numpy_int_seeds_give_the_same_draws(model, cand) -> None:
    assert torch.equal(
        acq.Random(seed=np.int64(3)).score(model, cand), acq.Random(seed=3).score(model, cand)
    )
    a, b = acq.EPD(strategy="mc", seed=np.int64(3)), acq.EPD(strategy="mc", seed=3)
    assert a.seed == 3 and type(a.seed) is int
    assert torch.equal(a.score(model, cand), b.score(model, cand))
    h1, h2 = acq.Hedge(seed=np.int64(3)), acq.Hedge(seed=3)
    picks = []
    for h in (h1, h2):
        picks.append([(h.score(model, cand), h.last_choice)[1] for _ in range(10)])
    assert picks[0] == picks[1]
    assert acq.EPD(seed=None).seed is None and acq.EPD(seed=2**32 - 1).seed == 2**32 - 1


# ----------------------------------------------------------------------------- D5


def test_reps_weights_survive_an_overflowing_reward_range() -> None:
    # REPS weights do not change under R -> a R + b (eta scales with the range), so
    # [1e308, -1e308, 0] has the weights of [1, -1, 0]; before: all NaN
    w, eta = reps_weights([1e308, -1e308, 0.0], 0.5, return_eta=True)
    ref, ref_eta = reps_weights([1.0, -1.0, 0.0], 0.5, return_eta=True)
    assert torch.equal(w, ref)
    assert math.isclose(float(eta), float(ref_eta) * 1e308, rel_tol=1e-12)
    log_w = reps_log_weights([1e308, -1e308, 0.0], 0.5)
    assert torch.equal(log_w, reps_log_weights([1.0, -1.0, 0.0], 0.5))
    # a large epsilon (>= log N): greedy, all mass on the best sample
    assert torch.equal(reps_weights([1e308, -1e308, 0.0], 5.0), torch.tensor([1.0, 0.0, 0.0]))
    # largest finite range: still finite weights summing to 1
    big = np.finfo(np.float64).max
    w = reps_weights([big, -big, 0.0], 0.5)
    assert bool(torch.isfinite(w).all()) and math.isclose(float(w.sum()), 1.0)


def test_reps_rows_that_do_not_overflow_are_unchanged() -> None:
    rows = torch.tensor(
        [[0.3, -1.2, 2.5, 0.0], [5.0, 5.0, 5.0, 5.0], [1.0, 2.0, 3.0, 4.0]], dtype=torch.float64
    )
    alone = reps_weights(rows, 0.4)
    huge = torch.tensor([[1e308, -1e308, 0.0, 1.0]], dtype=torch.float64)
    mixed = reps_weights(torch.cat([rows, huge]), 0.4)
    assert torch.equal(mixed[:3], alone)
    assert torch.equal(mixed[3], reps_weights([1.0, -1.0, 0.0, 1e-308], 0.4))


@pytest.mark.parametrize(
    "rewards",
    [
        ["1", "2", "3"],
        np.array([1 + 5j, 2 + 0j]),
        [1 + 5j, 2.0],
        [True, False],
        [1.0, True],
        np.array([True, False]),
        torch.tensor([True, False]),
        [[True, False], [False, True]],
        [None, 1.0],
    ],
    ids=[
        "str",
        "np-complex",
        "complex",
        "bools",
        "a-bool",
        "np-bools",
        "torch-bools",
        "2d",
        "none",
    ],
)
def test_reps_refuses_rewards_that_are_no_numbers(rewards: Any) -> None:
    for fn in (reps_weights, reps_log_weights):
        with pytest.raises(ValueRangeError, match=r"^rewards:"):
            fn(rewards, 0.1)


def test_reps_keeps_int_and_float32_rewards() -> None:
    ref = reps_weights([1.0, 2.0, 3.0], 0.1)
    assert torch.equal(reps_weights([1, 2, 3], 0.1), ref)
    assert torch.equal(reps_weights(np.array([1, 2, 3], dtype=np.int64), 0.1), ref)
    assert torch.equal(reps_weights(np.array([1, 2, 3], dtype=np.float32), 0.1), ref)
    assert torch.equal(reps_weights(torch.tensor([1.0, 2.0, 3.0]), 0.1), ref)


# ----------------------------------------------------------------------------- D8


def _outcome(traj: Any) -> np.ndarray:
    return np.array([float(len(traj.actions))])


@pytest.mark.parametrize(
    "seed", [2.5, "3", np.float64(3.0), -1, True, np.bool_(True), 3 + 0j], ids=repr
)
def test_reset_seed_is_refused_as_gymnasium_refuses_it(seed: Any) -> None:
    env = arl.OutcomeWrapper(gym.make("Pendulum-v1"), _outcome)
    with pytest.raises(gym.error.Error) as info:
        env.reset(seed=seed)
    assert isinstance(info.value, ValueRangeError) and _names(info.value, "seed")
    assert env._replay is None  # nothing was started


def test_reset_seed_keeps_ints_and_numpy_ints() -> None:
    a = arl.OutcomeWrapper(gym.make("Pendulum-v1"), _outcome)
    b = arl.OutcomeWrapper(gym.make("Pendulum-v1"), _outcome)
    obs_a, _ = a.reset(seed=np.int64(3))
    obs_b, _ = b.reset(seed=3)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert a._replay.seed == 3 and type(a._replay.seed) is int
    obs_a, _ = a.reset()  # the next reseeded episode matches too
    obs_b, _ = b.reset()
    np.testing.assert_array_equal(obs_a, obs_b)
    assert a._replay.seed == b._replay.seed
    assert a.reset(seed=2**40)[0] is not None  # Gymnasium takes large seeds too


# ----------------------------------------------------------------------------- D9

SCORERS = [acq.PI, acq.EI, acq.UCB, acq.LCB, acq.Random, acq.Hedge, acq.EPD]


@pytest.mark.parametrize("cls", SCORERS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("bad", [None, "model", object()], ids=["None", "str", "object"])
def test_score_refuses_a_model_that_is_no_reward_model(cls: type, bad: Any, cand) -> None:
    with pytest.raises(ConfigurationError, match=r"^model: expected a GPRewardModel"):
        cls().score(bad, cand)


@pytest.mark.parametrize("bad", ["reps", 3, [0.5, 0.5]], ids=repr)
def test_epd_score_refuses_a_policy_update_that_is_not_callable(model, cand, bad: Any) -> None:
    with pytest.raises(ConfigurationError, match=r"^policy_update: expected None, a PolicyUpdate"):
        acq.EPD().score(model, cand, policy_update=bad)


@pytest.mark.parametrize(
    ("update", "why"),
    [
        (lambda r: torch.full_like(r, math.nan), "NaN weights"),
        (lambda r: -torch.ones_like(r), "weights >= 0"),
        (lambda r: torch.softmax(r, -1) - 0.5, "weights >= 0"),
    ],
    ids=["nan", "negative", "partly-negative"],
)
def test_epd_score_refuses_nan_or_negative_weights(model, cand, update, why: str) -> None:
    with pytest.raises(ValueRangeError, match=r"^policy_update:") as info:
        acq.EPD().score(model, cand, policy_update=update)
    assert why in str(info.value)


def test_epd_score_keeps_valid_policy_updates(model, cand) -> None:
    softmax = lambda r: torch.softmax(r, dim=-1)  # noqa: E731
    scores = acq.EPD().score(model, cand, policy_update=softmax)
    assert bool(torch.isfinite(scores).all()) and bool((scores >= 0).all())
    fused = acq.EPD(epsilon=0.4).score(model, cand)
    assert torch.equal(fused, acq.EPD(epsilon=0.4).score(model, cand, policy_update=None))


# ----------------------------------------------------------------------------- D11


@pytest.mark.parametrize("portfolio", ["pi", b"pi", 3])
def test_hedge_refuses_a_string_portfolio(portfolio: Any) -> None:
    with pytest.raises(ConfigurationError, match=r"^portfolio:"):
        acq.Hedge(portfolio=portfolio)


@pytest.mark.parametrize(
    ("portfolio", "pattern"),
    [
        (["pi", "nope"], r"^portfolio\[1\]: acquisition: expected one of"),
        ([acq.PI(), 3], r"^portfolio\[1\]: expected an Acquisition"),
        ([acq.PI(), acq.EPD()], r"^portfolio\[1\]: EPD cannot be a GP-Hedge member"),
        ([("pi", {"xi": -1.0})], r"^portfolio\[0\]: xi: expected a number >= 0"),
        ([("ei", {"kapa": 1})], r"^portfolio\[0\]: acquisition: 'ei' takes no \['kapa'\]"),
    ],
)
def test_hedge_names_the_bad_member(portfolio: list[Any], pattern: str) -> None:
    with pytest.raises((ConfigurationError, ValueRangeError)) as info:
        acq.Hedge(portfolio=portfolio)
    assert re.match(pattern, str(info.value)), str(info.value)


def test_hedge_portfolios_that_worked_still_work() -> None:
    hedge = acq.Hedge(("pi", "ei", ("ucb", {"delta": 0.2})))
    assert [type(m).__name__ for m in hedge.portfolio] == ["PI", "EI", "UCB"]
    assert hedge.portfolio[2].delta == 0.2
    assert len(acq.Hedge(m for m in [acq.PI(), acq.LCB()]).portfolio) == 2
