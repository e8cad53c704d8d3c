"""Checks shared by the MuJoCo task tests (five-link, via points, pendulum, grasping).

Plain helper functions, each written once and called with the task's own numbers; the
assertions live here, the tolerances are the ones the task tests always used.
"""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
import sys
import textwrap
from collections.abc import Callable, Iterable, Mapping, Sequence

import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env

from arl_wrappers.errors import ShapeError, ValueRangeError

requires_osmesa = pytest.mark.skipif(
    ctypes.util.find_library("OSMesa") is None,
    reason="libosmesa6 is not installed (apt-get install -y libosmesa6; scripts/install.sh does)",
)

_OSMESA_PREAMBLE = """\
import os
os.environ["MUJOCO_GL"] = "osmesa"
os.environ["PYOPENGL_PLATFORM"] = "osmesa"
import json
import numpy as np
from gymnasium.utils.env_checker import check_env

def opened(cls, *args):
    env = cls(*args, render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    return env, env.render()

def opened_pair(step_cls, episodic_cls):
    return (*opened(step_cls), *opened(episodic_cls))

def stepped(env, action):
    env.step(action)
    return env.render()

def changed(a, b):
    return int((np.abs(a.astype(int) - b.astype(int)).max(axis=-1) > 40).sum())

def check_envs(*envs):
    for e in envs:
        check_env(e)  # with its render check

def report(first, none, **extra):
    print(json.dumps({
        "shape": list(first.shape), "dtype": str(first.dtype), "std": float(first.std()),
        "none": none, **extra,
    }))

def report_pair(f0, e0, e1, none, **extra):
    report(
        f0, none, eshape=list(e1.shape), edtype=str(e1.dtype),
        start_equal=bool(np.array_equal(f0, e0)), moved=changed(e1, e0), **extra,
    )
"""


def check_env_test(cases: Mapping[str, Callable]) -> Callable:
    """A test running gymnasium's ``check_env`` on each named env factory of ``cases``.

    Assign it to a ``test_*`` name in the task's test module; the ids are the keys.
    """

    @pytest.mark.parametrize("make", list(cases.values()), ids=list(cases))
    def test_check_env(make: Callable) -> None:
        """Gymnasium's ``check_env`` on the unwrapped env (rendering is checked elsewhere)."""
        check_env(make().unwrapped, skip_render_check=True)

    return test_check_env


def assert_module_prefixed_ids_make(env_ids: Sequence[str], class_names: Sequence[str]) -> None:
    """In a fresh interpreter outside the repo, ``gym.make("arl_envs:" + id)`` works."""
    code = textwrap.dedent(
        f"""
        import gymnasium as gym
        for env_id in {tuple(env_ids)!r}:
            env = gym.make("arl_envs:" + env_id)
            env.reset(seed=0)
            print(type(env.unwrapped).__name__)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/"
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == list(class_names)


def run_render_script(body: str) -> dict:
    """Run ``body`` under OSMesa in a subprocess; return the JSON its ``report`` prints.

    In a subprocess: MUJOCO_GL must be set before mujoco is first imported. The script
    has ``opened`` / ``opened_pair`` (160 x 120 rgb_array envs reset with seed 0, and
    their first frames), ``stepped`` (step, then render), ``changed`` (pixels off by more
    than 40), ``check_envs`` (gymnasium's check with its render check) and ``report`` /
    ``report_pair``. Asserts what every task reports: ``shape`` / ``dtype`` of the first
    frame a 120 x 160 RGB uint8 image that is not blank (``std`` > 5), and ``none`` (no
    frame without a render mode).
    """
    code = _OSMESA_PREAMBLE + textwrap.dedent(body)
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["shape"] == [120, 160, 3] and res["dtype"] == "uint8"
    assert res["std"] > 5.0  # not a blank frame
    assert res["none"]
    return res


def run_pair_render_script(body: str) -> dict:
    """``run_render_script`` for a step env and its episodic env (``report_pair``).

    Also asserts the episodic frame after a step ``e1`` is a 120 x 160 RGB uint8 image
    and that the episodic env shows the start pose before any step (``start_equal``);
    ``moved`` (pixels changed between ``e0`` and ``e1``) is left to the task.
    """
    res = run_render_script(body)
    assert res["eshape"] == [120, 160, 3] and res["edtype"] == "uint8"
    assert res["start_equal"]  # the episodic env shows the start pose before any step
    return res


def run_dmp_targets_through_step_env(env, targets: np.ndarray, n_steps: int) -> tuple:
    """Step ``env`` (already reset) through ``targets``; the episode ends on the last one.

    Asserts, each step, termination only at the end, no truncation and the time feature
    ``obs[-1] == (k + 1) / n_steps``; then that the reward is sparse (0 before the last
    step). Returns the observations after each step, the rewards and the final info.
    """
    observations, rewards = [], []
    for k, a in enumerate(targets):
        obs, r, terminated, truncated, info = env.step(a)
        observations.append(obs)
        rewards.append(r)
        assert terminated == (k == n_steps - 1) and not truncated
        assert obs[-1] == pytest.approx((k + 1) / n_steps)
    assert rewards[:-1] == [0.0] * (n_steps - 1)
    return observations, rewards, info


def assert_reset_needed_after_the_end(env, action: np.ndarray) -> None:
    """A finished episode refuses to step; after a reset the env steps again."""
    with pytest.raises(ResetNeeded):
        env.step(action)
    env.reset()
    env.step(action)  # fine again after reset


def assert_step_env_deterministic(make: Callable, actions: np.ndarray, seed: int = 42) -> None:
    """Two fresh envs reset with one seed and fed the same actions observe the same."""

    def run() -> np.ndarray:
        env = make()
        obs = [env.reset(seed=seed)[0]]
        obs += [env.step(a)[0] for a in actions]
        return np.stack(obs)

    np.testing.assert_array_equal(run(), run())


def assert_episodic_deterministic(
    make: Callable[[bool], object], omegas: np.ndarray, same: Iterable[str]
) -> None:
    """Fast and generic path alike: two envs reset with seed 5 give the same infos.

    ``make(fast)`` builds the env; ``same`` names the info entries compared with ``==``
    besides the outcome (compared exactly).
    """
    same = tuple(same)
    for fast in (True, False):
        outs = []
        for _ in range(2):
            env = make(fast)
            env.reset(seed=5)
            outs.append([env.step(w)[4] for w in omegas])
        for i1, i2 in zip(*outs, strict=True):
            np.testing.assert_array_equal(i1["outcome"], i2["outcome"])
            for key in same:
                assert i1[key] == i2[key]


def assert_batched_fast_equals_generic(fast: dict, generic: dict) -> None:
    """The batched ``mujoco.rollout`` path and the generic gym step loop agree."""
    np.testing.assert_allclose(fast["outcomes"], generic["outcomes"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast["rewards"], generic["rewards"], rtol=0, atol=1e-9)


def assert_adapter_matches_fast_env(
    adapter, fast_env, omegas: np.ndarray, outcomes: np.ndarray, *, adapter_rtol: float = 0.0
) -> None:
    """One gym step per omega: the plain DMP adapter and the fast env give ``outcomes``.

    The fast env reproduces them exactly, the adapter over the step env to 1e-12 (and
    ``adapter_rtol``); rewards agree to 1e-9, info keys and inner seeds are the same.
    """
    adapter.reset(seed=0)
    fast_env.reset(seed=0)
    for w, expected in zip(omegas, outcomes, strict=True):
        _, r_a, _, _, info_a = adapter.step(w)
        _, r_f, _, _, info_f = fast_env.step(w)
        np.testing.assert_allclose(info_a["outcome"], expected, rtol=adapter_rtol, atol=1e-12)
        np.testing.assert_array_equal(info_f["outcome"], expected)
        assert r_a == pytest.approx(r_f, abs=1e-9)
        assert set(info_a) == set(info_f)
        assert info_a["inner_seed"] == info_f["inner_seed"]


def first_step_rewards(envs: Sequence, omega: np.ndarray) -> list[float]:
    """Reset each env with seed 0, then step each once with ``omega``; the rewards."""
    for env in envs:
        env.reset(seed=0)
    return [env.step(omega)[1] for env in envs]


def stored_fixture(path, *keys: str):
    """The JSON fixture at ``path``, indexed by ``keys`` in turn."""
    with open(path) as fh:
        value = json.load(fh)
    for key in keys:
        value = value[key]
    return value


def assert_bad_actions_raise(env, n: int, *, nan_index: int = 0) -> None:
    """A reset env names the wrong action length and a non-finite entry."""
    env.reset(seed=0)
    with pytest.raises(ShapeError, match=rf"^action: expected {n} entries, got {n - 1}"):
        env.step(np.zeros(n - 1))
    bad = np.zeros(n)
    bad[nan_index] = np.nan
    with pytest.raises(ValueRangeError, match=r"^action: expected finite values"):
        env.step(bad)
