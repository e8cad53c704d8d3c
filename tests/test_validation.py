"""The shared integer check and the arguments that use it."""

from __future__ import annotations

import numpy as np
import pytest

from arl_wrappers._validation import check_int, is_int
from arl_wrappers.errors import ConfigurationError, ValueRangeError


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (3, True),
        (np.int64(3), True),
        (np.uint8(0), True),
        (-1, True),
        (True, False),
        (np.bool_(True), False),
        (3.0, False),
        (np.float64(3.0), False),
        ("3", False),
        (None, False),
        (np.array(3), False),
    ],
)
def test_is_int(value: object, expected: bool) -> None:
    assert is_int(value) is expected


def test_check_int_returns_python_int() -> None:
    out = check_int(np.int32(7), "n")
    assert out == 7 and type(out) is int
    assert check_int(0, "n", 0) == 0
    assert check_int(5, "n", 1, 5) == 5
    assert check_int(-9, "n", None) == -9
    assert check_int(None, "n", optional=True) is None


@pytest.mark.parametrize(
    ("value", "kwargs", "message"),
    [
        (0, {}, "n: expected an int >= 1, got 0"),
        (True, {}, "n: expected an int >= 1, got True"),
        (2.0, {"minimum": 0}, "n: expected an int >= 0, got 2.0"),
        (6, {"maximum": 5}, "n: expected an int in [1, 5], got 6"),
        (6, {"minimum": None, "maximum": 5}, "n: expected an int <= 5, got 6"),
        ("1", {"minimum": None}, "n: expected an int, got '1'"),
        (None, {}, "n: expected an int >= 1, got None"),
        (0, {"optional": True}, "n: expected an int >= 1 or None, got 0"),
    ],
)
def test_check_int_refuses(value: object, kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigurationError) as info:
        check_int(value, "n", **kwargs)
    assert str(info.value) == message


def test_check_int_error_class() -> None:
    with pytest.raises(ValueRangeError, match=r"^levels: expected an int >= 2, got 1$"):
        check_int(1, "levels", 2, error=ValueRangeError)


def test_numpy_counts_pass_where_python_ints_do() -> None:
    from arl_wrappers import GPRewardModel, NoisyOracle
    from arl_wrappers.oracle import QuantizedRater

    model = GPRewardModel(np.int64(2), n_restarts=np.int64(1), max_iter=np.int32(5))
    assert (model.outcome_dim, model.n_restarts, model.max_iter) == (2, 1, 5)
    assert type(model.n_restarts) is int
    rater = QuantizedRater(lambda ep: 0.0, rating_range=(0.0, 10.0), levels=np.int64(3))
    assert rater.levels == 3 and rater.grid.tolist() == [0.0, 5.0, 10.0]
    with pytest.raises(ValueRangeError, match=r"^levels: expected an int >= 2, got 2\.0$"):
        QuantizedRater(lambda ep: 0.0, rating_range=(0.0, 10.0), levels=2.0)
    with pytest.raises(ConfigurationError, match=r"^seed: expected an int >= 0, got -1$"):
        GPRewardModel(2, seed=-1)
    assert NoisyOracle(lambda ep: 0.0, seed=np.int64(1)).noise_std == 20.0


def test_per_kind_caps_are_checked_and_the_mapping_is_left_alone() -> None:
    from arl_wrappers.learner import _check_kind_caps

    caps = {"rating": np.int64(2), "comparison": None}
    out = _check_kind_caps(caps)
    assert out == {"rating": 2, "comparison": None}
    assert type(out["rating"]) is int and type(caps["rating"]) is np.int64
    with pytest.raises(
        ConfigurationError,
        match=r"^max_queries_per_iteration\['comparison'\]: expected an int >= 0 or None, got -1$",
    ):
        _check_kind_caps({"comparison": -1})
