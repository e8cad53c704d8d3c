"""TorchRL PPO on Pendulum-v1 without its reward function: a GP reward over outcomes.

The agent never sees Pendulum's reward. Each worker env of a ``ParallelEnv`` carries
an :class:`arl_wrappers.torchrl.ActiveRewardTransform` in the *outcome-only* mode:
it records, at each episode's last step, the outcome — here the final observation
(cos θ, sin θ, θ̇) — and the env's own return (monitoring, and what the programmed
rater judges), and sets the reward to 0. The reward model lives in this (trainer)
process: once per collected batch :func:`arl_wrappers.torchrl.relabel` hands the
batch's finished episodes to the learner (EPD decides which few to show a
:class:`arl_wrappers.NoisyOracle` that rates the true return with Gaussian noise)
and writes μ(o) at the episode ends; then GAE and a few clipped-PPO epochs run on it.

Each batch holds whole episodes (``frames_per_batch`` is a multiple of the episode
length times the workers), so every episode is rated and rewarded in the batch it
ends in. This is a wiring example, not a tuned agent: Pendulum's swing-up needs far
more steps than the defaults here.

Run: ``python examples/torchrl_ppo.py [--iterations 50]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, ParallelEnv, TransformedEnv
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

import arl_wrappers as arl
from arl_wrappers._args import parse_args
from arl_wrappers.acquisition import EPD, REPSPolicyUpdate
from arl_wrappers.torchrl import ActiveRewardTransform, relabel

#: o = the final observation (cos θ, sin θ, θ̇) of a Pendulum-v1 episode.
OUTCOME = slice(0, 3)


@dataclass
class Args:
    """TorchRL PPO on Pendulum-v1 trained on a learned reward (EPD + a noisy oracle)."""

    iterations: int = 20
    """collected batches (one learner iteration and one PPO update each)"""
    workers: int = 2
    """ParallelEnv worker processes"""
    horizon: int = 100
    """episode length (the env's time limit)"""
    episodes_per_worker: int = 2
    """whole episodes each worker collects per batch"""
    epochs: int = 4
    """PPO epochs per batch"""
    lr: float = 3e-4
    """Adam learning rate"""
    noise_std: float = 20.0
    """std of the oracle's rating noise, in return units"""
    kappa: float = 0.02
    """EPD's query threshold κ (nats)"""
    epsilon: float = 0.5
    """KL bound ε of the surrogate episodic-REPS policy update EPD scores with"""
    seed: int = 0
    """seed of the envs, the networks, the oracle and the GP restarts"""


def make_env(horizon: int) -> TransformedEnv:
    """A worker env: Pendulum with the outcome-only transform (no reward model here)."""
    env = GymEnv("Pendulum-v1", max_episode_steps=horizon)
    return TransformedEnv(env, ActiveRewardTransform(OUTCOME))


class _MakeEnv:
    """A picklable env factory for the worker processes."""

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon

    def __call__(self) -> TransformedEnv:
        return make_env(self.horizon)


def build_agent(env: TransformedEnv) -> tuple[ProbabilisticActor, ValueOperator]:
    """A tanh-Gaussian actor and a value net, small MLPs over the observation."""
    spec = env.action_spec_unbatched
    n_act = spec.shape[-1]
    actor_net = nn.Sequential(
        MLP(out_features=2 * n_act, num_cells=[64, 64], activation_class=nn.Tanh),
        NormalParamExtractor(),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        spec=spec,
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=True,
    )
    critic = ValueOperator(
        MLP(out_features=1, num_cells=[64, 64], activation_class=nn.Tanh), in_keys=["observation"]
    )
    env.rollout(3, actor)  # initialise the lazy layers
    critic(env.reset())
    return actor, critic


def main(args: Args) -> dict[str, float]:
    torch.manual_seed(args.seed)
    env = ParallelEnv(args.workers, _MakeEnv(args.horizon), mp_start_method="fork")
    env.set_seed(args.seed)
    actor, critic = build_agent(env)
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=args.noise_std, seed=args.seed)
    learner = arl.ActiveRewardLearner(
        arl.GPRewardModel(outcome_dim=3, seed=args.seed),
        oracle,
        acquisition=EPD(kappa=args.kappa, epsilon=args.epsilon),
    )
    policy_update = REPSPolicyUpdate(args.epsilon)
    frames = args.workers * args.horizon * args.episodes_per_worker
    collector = Collector(
        env,
        actor,
        frames_per_batch=frames,
        total_frames=frames * args.iterations,
        auto_register_policy_transforms=False,
    )
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic)
    loss_fn = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=1e-3)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=args.lr)
    first_return = last_return = float("nan")
    try:
        for i, batch in enumerate(collector):
            result = relabel(batch, learner, policy_update=policy_update)
            true_return = float(torch.tensor([ep.true_return for ep in result.episodes]).mean())
            if i == 0:
                first_return = true_return
            last_return = true_return
            with torch.no_grad():
                advantage(batch)
            data = batch.reshape(-1)
            for _ in range(args.epochs):
                losses = loss_fn(data)
                loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                optim.zero_grad()
                loss.backward()
                optim.step()
            collector.update_policy_weights_()
            print(
                f"iter {i:3d}  episodes {len(result.episodes)}  queries {len(result.queries)}  "
                f"true return {true_return:9.2f}  μ at ends {result.rewards.mean():8.2f}"
            )
    finally:
        collector.shutdown()
        if not env.is_closed:
            env.close()
    print(f"queries used: {learner.total_queries} over {learner.iteration} iterations")
    return {
        "first_return": first_return,
        "final_return": last_return,
        "queries": float(learner.total_queries),
        "iterations": float(learner.iteration),
    }


if __name__ == "__main__":
    main(parse_args(Args))
