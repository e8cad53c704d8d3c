"""Every example runs end to end with a tiny budget."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("acquisition", ["epd", "pi"])
def test_synthetic_2d(acquisition, capsys):
    ex = load("synthetic_2d")
    per_iteration = ex.main(ex.Args(acquisition=acquisition, iterations=4, samples=15))
    out = capsys.readouterr().out
    assert out.count("iter ") == 4 and len(per_iteration) == 4
    assert sum(per_iteration) >= 1  # the first iteration always asks (the prior is uncertain)


def test_sb3_ppo_reacher(capsys):
    ex = load("sb3_ppo_reacher")
    args = ex.Args(total_timesteps=512, n_envs=2, n_steps=128, batch_size=128, eval_episodes=1)
    result = ex.main(args)
    out = capsys.readouterr().out
    assert "initial policy: true return" in out and "final policy:   true return" in out
    assert "queries used:" in out
    assert result["iterations"] == 2 and result["queries"] >= 1  # the prior is uncertain


def test_sb3_sac_pendulum(capsys):
    ex = load("sb3_sac_pendulum")
    # two iterations of two 200-step episodes (EPD needs >= 2 samples to move an update)
    args = ex.Args(total_timesteps=800, learning_starts=700, refit_every=2, eval_episodes=1)
    result = ex.main(args)
    out = capsys.readouterr().out
    assert "initial policy: true return" in out and "queries used:" in out
    assert result["iterations"] == 2 and result["queries"] >= 1


def test_reps_quadratic(capsys):
    ex = load("reps_quadratic")
    history = ex.main(ex.Args(iterations=3, samples=10, dim=2))
    out = capsys.readouterr().out
    assert out.count("iter ") == 3 and len(history) == 3
    assert 1 <= history[-1]["total_queries"] < 30  # fewer ratings than samples


def test_sb3_fetch_reach(capsys):
    pytest.importorskip("gymnasium_robotics")
    ex = load("sb3_fetch_reach")
    args = ex.Args(total_timesteps=400, n_envs=2, n_steps=100, batch_size=100, eval_episodes=1)
    result = ex.main(args)
    out = capsys.readouterr().out
    assert "initial policy: true return" in out and "queries used:" in out
    assert result["iterations"] == 2 and result["queries"] >= 1


def test_torchrl_ppo(capsys):
    pytest.importorskip("torchrl")
    ex = load("torchrl_ppo")
    result = ex.main(ex.Args(iterations=2, horizon=10, epochs=1))
    out = capsys.readouterr().out
    assert out.count("iter ") == 2 and "queries used:" in out
    assert result["iterations"] == 2 and result["queries"] >= 1  # the prior is uncertain


def test_torchrl_ray(capsys):
    pytest.importorskip("torchrl")
    pytest.importorskip("ray", reason="ray is not installed (pip install -e '.[ray]')")
    import ray

    assert not ray.is_initialized()  # the example starts (and stops) its own local Ray
    ex = load("torchrl_ray")
    args = ex.Args(iterations=2, workers=1, num_cpus=1, horizon=10, epochs=1, eval_episodes=1)
    result = ex.main(args)
    out = capsys.readouterr().out
    assert out.count("iter ") == 2 and "queries used:" in out
    assert result["iterations"] == 2 and result["queries"] >= 1  # the prior is uncertain
    assert not ray.is_initialized()  # the collector stopped the Ray it started


def test_sb3_sac_pendulum_step_model(capsys):
    ex = load("sb3_sac_pendulum")
    args = ex.Args(
        total_timesteps=800, learning_starts=700, refit_every=2, eval_episodes=1, step_model=True
    )
    result = ex.main(args)
    out = capsys.readouterr().out
    assert "queries used:" in out
    assert result["iterations"] == 2 and result["queries"] >= 1


def test_sb3_ppo_pendulum_steps(capsys):
    ex = load("sb3_ppo_pendulum_steps")
    args = ex.Args(total_timesteps=800, n_steps=400, update_every=2, eval_episodes=1)
    result = ex.main(args)
    out = capsys.readouterr().out
    assert "final policy: true return" in out and "queries used:" in out
    assert result["iterations"] == 2 and result["queries"] >= 1  # the prior is uncertain


@pytest.mark.parametrize("query", ["rating", "comparison"])
def test_sb3_ppo_pendulum_person_unattended(query, capsys):
    ex = load("sb3_ppo_pendulum_person")
    args = ex.Args(
        oracle="noisy",
        query=query,
        total_timesteps=800,
        n_steps=400,
        update_every=2,
        eval_episodes=1,
    )
    result = ex.main(args)
    out = capsys.readouterr().out
    assert "final policy: true return" in out and "queries used:" in out
    assert result["iterations"] == 2 and result["queries"] >= 1  # the prior is uncertain
