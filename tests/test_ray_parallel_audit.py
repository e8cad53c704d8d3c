"""Trainer-side checks of arl_wrappers.torchrl_ray (the seed, the outcome against the
env's observation spec) and a ``meanwhile`` that calls ``_parallel.run_blocks`` itself.

No Ray cluster: the factories and ``ray_collector``'s checks run in this process, and
``ray_collector`` is stopped before ``RayCollector`` (a stand-in records its arguments).
"""

from __future__ import annotations

import functools
import threading
import time
import types
import warnings
from typing import Any

import pytest
import torch

from arl_wrappers import _parallel
from arl_wrappers.errors import ConfigurationError, ShapeError
from arl_wrappers.experiments.config import MAX_SEED

pytest.importorskip("torchrl")

import torchrl.collectors.distributed as trl_distributed  # noqa: E402
from torchrl.envs import GymEnv  # noqa: E402

from arl_wrappers import torchrl_ray  # noqa: E402
from arl_wrappers.outcomes import FinalObservation  # noqa: E402
from arl_wrappers.torchrl import OUTCOME_KEY  # noqa: E402
from arl_wrappers.torchrl_ray import OutcomeEnvFactory, ray_collector  # noqa: E402

HORIZON = 5
PENDULUM = functools.partial(GymEnv, "Pendulum-v1", max_episode_steps=HORIZON)


class _CountingMaker:
    """``PENDULUM`` that keeps the envs it built (to count them and see them closed)."""

    def __init__(self) -> None:
        self.built: list[Any] = []

    def __call__(self) -> GymEnv:
        env = PENDULUM()
        self.built.append(env)
        return env


class _FakeRayCollector:
    """Stands in for RayCollector: records the factories, starts nothing."""

    last: _FakeRayCollector | None = None

    def __init__(self, create_env_fn: list[OutcomeEnvFactory], **kwargs: Any) -> None:
        self.factories = create_env_fn
        self.kwargs = kwargs
        _FakeRayCollector.last = self

    def shutdown(self) -> None:
        """Nothing to stop."""


@pytest.fixture
def no_ray(monkeypatch: pytest.MonkeyPatch) -> type[_FakeRayCollector]:
    """``ray_collector`` with a Ray that is not initialised and a RayCollector stand-in."""
    monkeypatch.setattr(
        torchrl_ray, "_import_ray", lambda: types.SimpleNamespace(is_initialized=lambda: False)
    )
    monkeypatch.setattr(trl_distributed, "RayCollector", _FakeRayCollector)
    _FakeRayCollector.last = None
    return _FakeRayCollector


def _first_observation(env: Any) -> list[float]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return env.reset()["observation"].tolist()


# ------------------------------------------------------------------ 1. the seed
@pytest.mark.parametrize("seed", [-1, MAX_SEED + 1, 1.5, True])
def test_env_factory_refuses_a_seed_outside_0_to_max_seed(seed: Any) -> None:
    maker = _CountingMaker()
    with pytest.raises(
        ConfigurationError, match=rf"^seed: expected an int in \[0, {MAX_SEED}\] or None, got "
    ):
        OutcomeEnvFactory(maker, slice(0, 3), seed=seed)
    assert maker.built == []  # refused before any env is built


def test_env_factory_takes_the_largest_seed_and_seeds_every_env_alike() -> None:
    assert MAX_SEED == 2**32 - 1
    factory = OutcomeEnvFactory(PENDULUM, slice(0, 3), seed=MAX_SEED)
    assert factory.seed == MAX_SEED
    first, again = _first_observation(factory()), _first_observation(factory())
    assert first == again and len(first) == 3
    other = _first_observation(OutcomeEnvFactory(PENDULUM, slice(0, 3), seed=0)())
    assert other != first


def test_ray_collector_refuses_a_negative_seed_before_ray(no_ray) -> None:
    with pytest.raises(ConfigurationError, match=r"^seed: expected an int in \[0, 4294967295\]"):
        ray_collector(PENDULUM, slice(0, 3), frames_per_batch=10, seed=-1)
    assert no_ray.last is None


def test_ray_collector_caps_the_seed_so_the_last_worker_seed_fits(no_ray) -> None:
    with pytest.raises(
        ConfigurationError,
        match=(
            r"^seed: worker i's env is seeded with seed \+ i, so with num_workers=3 "
            rf"expected an int in \[0, {MAX_SEED - 2}\] \(the largest seed is {MAX_SEED}\), "
            rf"got {MAX_SEED - 1}$"
        ),
    ):
        ray_collector(PENDULUM, slice(0, 3), frames_per_batch=9, num_workers=3, seed=MAX_SEED - 1)
    assert no_ray.last is None
    collector = ray_collector(
        PENDULUM, slice(0, 3), frames_per_batch=9, num_workers=3, seed=MAX_SEED - 2
    )
    assert collector is no_ray.last
    assert [f.seed for f in collector.factories] == [MAX_SEED - 2, MAX_SEED - 1, MAX_SEED]


# ------------------------------------------- 2. the outcome against the env's spec
@pytest.mark.parametrize(
    ("outcome_fn", "kwargs", "error", "match"),
    [
        (
            [5],
            {},
            ConfigurationError,
            r"^outcome_fn: index \[5\] is out of range for the final observation "
            r"'observation' of env_maker\(\)'s env, which has 3 entries \(shape \(3,\)\)$",
        ),
        (3, {}, ConfigurationError, r"^outcome_fn: index 3 is out of range .* 3 entries"),
        (
            slice(5, 9),
            {},
            ConfigurationError,
            r"^outcome_fn: index slice\(5, 9, None\) selects no entries of the final "
            r"observation 'observation'",
        ),
        (
            FinalObservation(index=[5]),
            {},
            ShapeError,
            r"^index: \[5\] is out of range for the observation, of shape \(3,\)",
        ),
        (
            [0],
            {"observation_keys": ("pixels",)},
            ConfigurationError,
            r"^observation_keys: 'pixels' is not in the observation spec",
        ),
        (
            FinalObservation(),
            {"outcome_dim": 2},
            ShapeError,
            r"^outcome_dim: 2 but the outcome function gives 3 on this observation spec$",
        ),
        (
            lambda traj: traj.observations[-1],
            {},
            ConfigurationError,
            r"^outcome_dim: cannot tell the outcome length in advance",
        ),
    ],
)
def test_env_factory_checks_the_outcome_against_one_env_in_the_trainer(
    outcome_fn: Any, kwargs: dict[str, Any], error: type[Exception], match: str
) -> None:
    maker = _CountingMaker()
    with pytest.raises(error, match=match):
        OutcomeEnvFactory(maker, outcome_fn, **kwargs)
    assert len(maker.built) == 1 and maker.built[0].is_closed  # one env, closed again


def test_env_factory_accepts_a_fitting_index_and_closes_its_check_env() -> None:
    maker = _CountingMaker()
    factory = OutcomeEnvFactory(maker, [0, 2])
    assert len(maker.built) == 1 and maker.built[0].is_closed
    env = factory()  # what a worker runs
    assert tuple(env.observation_spec[OUTCOME_KEY].shape) == (2,)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        roll = env.rollout(HORIZON, break_when_any_done=False)
    last = roll["next", "observation"][-1]
    assert roll["next", OUTCOME_KEY][-1].tolist() == pytest.approx([last[0], last[2]])
    # NumPy's rules: a slice past the end is cut to the 3 entries, as in the worker
    assert OutcomeEnvFactory(PENDULUM, slice(0, 10))().observation_spec[OUTCOME_KEY].shape == (3,)


def test_check_env_false_builds_nothing_in_the_trainer() -> None:
    maker = _CountingMaker()
    factory = OutcomeEnvFactory(maker, [5], check_env=False)
    assert maker.built == [] and factory.outcome_fn == [5]
    with pytest.raises(ConfigurationError, match=r"^check_env: expected True or False, got 1$"):
        OutcomeEnvFactory(maker, [0], check_env=1)


def test_an_env_maker_failing_in_the_trainer_names_env_maker() -> None:
    def broken() -> GymEnv:
        raise RuntimeError("no simulator on this node")

    with pytest.raises(
        ConfigurationError,
        match=r"^env_maker: building one env in the trainer .* RuntimeError: no simulator "
        r"on this node; pass check_env=False",
    ):
        OutcomeEnvFactory(broken, [0])
    with pytest.raises(ConfigurationError, match=r"^env_maker: expected a callable returning a"):
        OutcomeEnvFactory(lambda: 3, [0])


def test_ray_collector_checks_the_outcome_once_before_any_worker(no_ray) -> None:
    maker = _CountingMaker()
    with pytest.raises(ConfigurationError, match=r"^outcome_fn: index \[5\] is out of range"):
        ray_collector(maker, [5], frames_per_batch=10, num_workers=2)
    assert no_ray.last is None  # no RayCollector, no Ray
    assert len(maker.built) == 1 and maker.built[0].is_closed
    maker.built.clear()
    collector = ray_collector(maker, [0, 1], frames_per_batch=10, num_workers=2, seed=7)
    assert len(maker.built) == 1  # one check env for both workers
    assert [(f.outcome_fn, f.seed) for f in collector.factories] == [([0, 1], 7), ([0, 1], 8)]
    maker.built.clear()
    ray_collector(maker, [5], frames_per_batch=10, num_workers=2, check_env=False)
    assert maker.built == [] and no_ray.last is not None


# ------------------------------------------- 3. run_blocks inside a meanwhile
def test_run_blocks_inside_meanwhile_runs_inline_without_deadlock(two_threads) -> None:
    lock = threading.Lock()
    outer: list[int] = []
    inner: list[tuple[int, int]] = []
    seen: dict[str, Any] = {}

    def meanwhile() -> None:
        seen["threads"] = torch.get_num_threads()
        seen["in_worker"] = _parallel.in_worker()
        seen["n_workers"] = _parallel.n_workers(True, 4, 2)
        _parallel.run_blocks(4, lambda b, s: inner.append((b, threading.get_ident())), True, 2)

    def work(b: int, scratch: dict[str, Any]) -> None:
        with lock:
            outer.append(b)

    def call() -> None:
        _parallel.run_blocks(6, work, True, 2, meanwhile=meanwhile)
        seen["caller"] = threading.get_ident()
        seen["after"] = (_parallel.n_workers(True, 4, 2), torch.get_num_threads())

    thread = threading.Thread(target=call, daemon=True)
    thread.start()
    thread.join(30)
    assert not thread.is_alive(), "run_blocks inside meanwhile deadlocked"
    assert sorted(outer) == list(range(6))
    # the nested blocks ran once each, in order, on the calling thread
    assert inner == [(b, seen["caller"]) for b in range(4)]
    # meanwhile is not made a worker otherwise: its thread count is the caller's
    assert seen["threads"] == 2 and seen["in_worker"] is False and seen["n_workers"] == 1
    assert seen["after"] == (2, 2)  # the mark is gone once meanwhile is done


def test_the_meanwhile_mark_is_reset_after_an_error(two_threads) -> None:
    def bad() -> None:
        _parallel.run_blocks(2, lambda b, s: None, True, 2)
        raise KeyError("meanwhile")

    with pytest.raises(KeyError, match="meanwhile"):
        _parallel.run_blocks(4, lambda b, s: None, True, 2, meanwhile=bad)
    assert _parallel.n_workers(True, 4, 2) == 2 and not _parallel.in_worker()
    idents: set[int] = set()
    lock = threading.Lock()

    def work(b: int, scratch: dict[str, Any]) -> None:
        with lock:
            idents.add(threading.get_ident())
        time.sleep(0.002)  # (lets a worker thread wake up and take blocks too)

    for _ in range(20):  # shared again: a worker thread takes blocks
        _parallel.run_blocks(40, work, True, 2)
        if idents - {threading.get_ident()}:
            break
    assert idents - {threading.get_ident()}
