"""Ray rollouts (arl_wrappers.torchrl_ray): a local 2-CPU Ray cluster, outcome-only remote
workers, trainer-side relabel with a live learner and its store, policy weights sent back."""

from __future__ import annotations

import functools
import subprocess
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("torchrl")

from tensordict.nn import TensorDictModule  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.envs import GymEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

import arl_wrappers as arl  # noqa: E402
from arl_wrappers.errors import ConfigurationError  # noqa: E402
from arl_wrappers.outcomes import Concat, FinalObservation, ObservationStatistic  # noqa: E402
from arl_wrappers.torchrl import OUTCOME_KEY, RETURN_KEY, relabel  # noqa: E402
from arl_wrappers.torchrl_ray import OutcomeEnvFactory, ray_collector  # noqa: E402

HORIZON = 5
WORKERS = 2
EPISODES_PER_WORKER = 2
FRAMES = WORKERS * EPISODES_PER_WORKER * HORIZON
ITERATIONS = 3
#: o = (cos θ_T, sin θ_T, mean θ̇ over the T+1 observations): needs the whole trajectory
OUTCOME = Concat(FinalObservation(index=[0, 1]), ObservationStatistic(index=[2], statistic="mean"))
#: module-level objects only (they pickle by reference): Ray workers cannot import this file
PENDULUM = functools.partial(GymEnv, "Pendulum-v1", max_episode_steps=HORIZON)


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[object]:
    """A local Ray instance with 2 CPUs for this module's tests."""
    ray = pytest.importorskip(
        "ray", reason="ray is not installed (pip install -e '.[ray]'): no Ray cluster to test"
    )
    if ray.is_initialized():  # pragma: no cover - another module's leftover
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def _pendulum_return(obs: torch.Tensor, action: torch.Tensor) -> float:
    """Pendulum-v1's own return from the states s_t ``(T, 3)`` and actions ``(T, 1)``."""
    theta = torch.atan2(obs[:, 1].double(), obs[:, 0].double())
    u = action[:, 0].double().clamp(-2.0, 2.0)
    return float(-(theta**2 + 0.1 * obs[:, 2].double() ** 2 + 0.001 * u**2).sum())


def _episodes(batch) -> list[tuple[int, int, int]]:
    """(row, first step, last step) of every episode of a (workers, T) batch."""
    done = batch["next", "done"].squeeze(-1)
    return [(r, t - HORIZON + 1, t) for r, t in torch.nonzero(done).tolist()]


def _check_worker_outcomes(batch) -> None:
    """The workers' outcomes and returns equal OUTCOME / the env's return computed here."""
    for r, s, t in _episodes(batch):
        assert s >= 0 and not batch["next", "done"][r, s:t, 0].any()  # whole episodes
        observations = [batch["observation"][r, s].numpy()]
        observations += list(batch["next", "observation"][r, s : t + 1].numpy())
        traj = arl.Trajectory(observations=observations)
        np.testing.assert_allclose(
            batch["next", OUTCOME_KEY][r, t].numpy(), OUTCOME(traj), rtol=0, atol=1e-12
        )
        ret = _pendulum_return(batch["observation"][r, s : t + 1], batch["action"][r, s : t + 1])
        assert batch["next", RETURN_KEY][r, t, 0].item() == pytest.approx(ret, rel=1e-4)
        assert not batch["next", OUTCOME_KEY][r, s:t].any()  # 0 inside the episode


def test_ray_rollouts_relabel_and_train(ray_cluster, tmp_path: Path) -> None:
    torch.manual_seed(0)
    policy = TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])
    optim = torch.optim.SGD(policy.parameters(), lr=0.05)
    store = arl.RatingStore(tmp_path / "ratings.db", run_id="ray")
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=1.0, seed=0)
    model = arl.GPRewardModel(OUTCOME.dim, n_restarts=1, max_iter=50)
    learner = arl.ActiveRewardLearner(model, oracle, store=store)
    collector = ray_collector(
        PENDULUM,
        OUTCOME,
        frames_per_batch=FRAMES,
        num_workers=WORKERS,
        policy=policy,
        total_frames=ITERATIONS * FRAMES,
        seed=0,
        collector_kwargs={"auto_register_policy_transforms": False},
    )
    rated: dict[str, tuple[np.ndarray, float]] = {}
    batches = 0
    try:
        for batch in collector:
            batches += 1
            assert batch.batch_size == (WORKERS, FRAMES // WORKERS)
            assert torch.all(batch["next", "reward"] == 0)  # outcome-only workers
            _check_worker_outcomes(batch)
            with torch.no_grad():  # the workers ran this process's current weights
                torch.testing.assert_close(batch["action"], policy(batch.clone())["action"])

            done = batch["next", "done"].squeeze(-1)
            result = relabel(batch, learner)
            assert len(result.episodes) == int(done.sum()) == WORKERS * EPISODES_PER_WORKER
            outcomes = batch["next", OUTCOME_KEY][done]
            mean, _ = learner.model.predict(outcomes.numpy())
            reward = batch["next", "reward"].squeeze(-1)
            torch.testing.assert_close(reward[done], mean.to(reward.dtype))
            assert torch.all(reward[~done] == 0) and torch.any(reward[done] != 0)
            for ep in result.episodes:
                rated[ep.episode_id] = (ep.outcome, ep.true_return)

            # a surrogate policy step: raise the actions of episodes with a high μ(o)
            weight = torch.zeros_like(reward)
            for (r, s, t), mu in zip(_episodes(batch), result.rewards, strict=True):
                weight[r, s : t + 1] = float(mu)
            weight = (weight - weight.mean()) / (weight.std() + 1e-8)
            before = policy.module.weight.detach().clone()
            loss = -(weight.unsqueeze(-1) * policy(batch.clone())["action"]).mean()
            optim.zero_grad()
            loss.backward()
            optim.step()
            assert not torch.equal(policy.module.weight, before)
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    assert batches == ITERATIONS
    assert learner.iteration == ITERATIONS and learner.total_queries >= 1
    records = store.records()
    assert len(records) == learner.total_queries == learner.model.n_ratings
    for rec in records:  # each stored rating is of an episode rolled out remotely
        outcome, true_return = rated[rec.episode_id]
        np.testing.assert_array_equal(rec.outcome, outcome)
        assert abs(rec.rating - true_return) < 5.0  # the oracle's noise σ = 1
    store.close()


def test_ray_collector_refuses_an_address_when_ray_is_running(ray_cluster) -> None:
    with pytest.raises(ConfigurationError, match=r"^address / ray_init: Ray is already"):
        ray_collector(PENDULUM, OUTCOME, frames_per_batch=10, address="auto")


# ---------------------------------------------- without a cluster (no ray needed)
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"frames_per_batch": 15, "num_workers": 2}, r"^frames_per_batch: 15 frames"),
        ({"frames_per_batch": 0}, r"^frames_per_batch: expected an int >= 1"),
        ({"frames_per_batch": 10, "num_workers": 0}, r"^num_workers: expected"),
        ({"frames_per_batch": 10, "total_frames": -1}, r"^total_frames: expected"),
        ({"frames_per_batch": 10, "address": ""}, r"^address: expected"),
        (
            {"frames_per_batch": 10, "address": "a:1", "ray_init": {"address": "b:2"}},
            r"^address: 'a:1' disagrees",
        ),
        ({"frames_per_batch": 10, "ray_init": "auto"}, r"^ray_init: expected a dict"),
        ({"frames_per_batch": 10, "transform_kwargs": {"learner": None}}, r"'learner' is not"),
        ({"frames_per_batch": 10, "sync": 1}, r"^sync: expected True or False"),
        ({"frames_per_batch": 10, "seed": 1.5}, r"^seed: expected an int"),
        ({"frames_per_batch": 10, "num_collectors": 2}, r"^num_collectors: set by ray_collector"),
    ],
)
def test_ray_collector_names_the_bad_argument(kwargs, match) -> None:
    with pytest.raises(ConfigurationError, match=match):
        ray_collector(PENDULUM, OUTCOME, **kwargs)


def test_env_factory_checks_its_arguments_in_the_trainer() -> None:
    with pytest.raises(ConfigurationError, match=r"^env_maker: expected a callable"):
        OutcomeEnvFactory("Pendulum-v1", OUTCOME)
    with pytest.raises(ConfigurationError, match=r"^outcome_fn: expected a callable or an index"):
        OutcomeEnvFactory(PENDULUM, "final")


def test_env_factory_pickles_and_builds_an_outcome_only_env() -> None:
    import pickle

    factory = pickle.loads(pickle.dumps(OutcomeEnvFactory(PENDULUM, OUTCOME)))
    env = factory()
    check_env_specs(env, seed=0)
    assert env.observation_spec[OUTCOME_KEY].shape == (3,)
    assert env.transform.learner is None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        roll = env.rollout(HORIZON, break_when_any_done=False)
    assert torch.all(roll["next", "reward"] == 0) and roll["next", "done"][-1].item()


def test_missing_ray_says_how_to_install_it() -> None:
    code = (
        "import sys; sys.modules['ray'] = None\n"  # import ray -> ImportError
        "import functools\n"
        "from torchrl.envs import GymEnv\n"
        "from arl_wrappers.errors import DependencyNotInstalled\n"
        "from arl_wrappers.torchrl_ray import ray_collector\n"
        "try:\n"
        "    ray_collector(functools.partial(GymEnv, 'Pendulum-v1'), slice(0, 2),\n"
        "                  frames_per_batch=10)\n"
        "except DependencyNotInstalled as e:\n"
        "    print(e.extra, '|', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    extra, message = out.stdout.strip().splitlines()[-1].split(" | ", 1)
    assert extra == "ray"
    assert message.startswith("ray: arl_wrappers.torchrl_ray (Ray rollouts) needs ray")
    assert "pip install 'arl-wrappers[ray]'" in message and 'pip install -e ".[ray]"' in message


def test_import_arl_wrappers_does_not_import_ray() -> None:
    # (torchrl itself imports ray when it is installed; arl_wrappers' core does not)
    code = "import sys, arl_wrappers; arl_wrappers.ActiveRewardLearner; print('ray' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "False"  # (pykeops may print a line first)
