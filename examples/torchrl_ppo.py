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

With ``--step-model true`` the reward model is a :class:`arl_wrappers.StepRewardModel`
instead: still rated per episode (the oracle sees the same noisy true return), but
over per-step features ψ_t = (cos θ, sin θ, θ̇, torque) (the default
``FlatStepFeatures`` of Pendulum's spaces, which the workers' transforms record with
``step_features=True``), so :func:`~arl_wrappers.torchrl.relabel` writes a dense
reward μ_f(ψ_t) at every step (plus the model's ``episode_offset``, 0 for this model,
at each episode's last step): an episode's rewards add up to its predicted rating.

Each batch holds whole episodes (``frames_per_batch`` = workers × episodes per worker ×
horizon, 4 × 5 × 200 = 4000 by default), so every episode is rated and rewarded in the
batch it ends in. PPO uses RL-Zoo's Pendulum settings adapted to TorchRL:
``ClipPPOLoss`` (clip 0.2, per-minibatch advantage normalisation, no entropy bonus,
an L2 value loss × 0.5), GAE γ = 0.9 λ = 0.95, Adam lr 1e-3, 10 epochs of minibatches
of 64, gradient-norm clip 0.5, separate 64-64 tanh actor and critic, a tanh-Gaussian
policy with a learned state-independent scale (instead of SB3's gSDE); 25 batches =
100,000 frames. ``--true-reward true`` trains on Pendulum's own reward instead (no
reward model, no ratings): the reference. At the end the deterministic policy (tanh of
the Gaussian mean, ``ExplorationType.DETERMINISTIC``) is evaluated on the true reward
of 10 standard 200-step episodes of a separate, seeded ``GymEnv("Pendulum-v1")``.

Measured (seed 0, the defaults, 100,000 frames; a 2-core CPU shared with another job,
one torch thread; "final policy" = the 10-episode evaluation):

- ``--step-model true``: final policy −160.3 with 9 ratings (``max_queries`` 100),
  training batches' mean true return −1329 → −229; 530 s wall time.
- ``--true-reward true`` (reference): final policy −142.4; −1329 → −217; 656 s.

(SB3 PPO with a StepRewardModel on these default features, the peer benchmark's
``step-flat`` arm, reached −162.5 ± 8.7 over 3 seeds after 98k steps:
``examples/sb3_ppo_pendulum_steps.py``.)

Run: ``python examples/torchrl_ppo.py --step-model true`` (``--true-reward true`` for the
reference, neither for the outcome GP); a quick wiring check: ``--iterations 2 --horizon
10 --epochs 1``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, GymEnv, ParallelEnv, TransformedEnv, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

import arl_wrappers as arl
from arl_wrappers.acquisition import EPD, REPSPolicyUpdate
from arl_wrappers.args import parse_args
from arl_wrappers.step_model import StepRewardModel
from arl_wrappers.torchrl import ActiveRewardTransform, relabel

#: o = the final observation (cos θ, sin θ, θ̇) of a Pendulum-v1 episode.
OUTCOME = slice(0, 3)
#: Pendulum-v1's own time limit: the evaluation's episode length.
EVAL_HORIZON = 200


@dataclass
class Args:
    """TorchRL PPO on Pendulum-v1 trained on a learned reward (EPD + a noisy oracle)."""

    iterations: int = 25
    """collected batches (one learner iteration and one PPO update each)"""
    workers: int = 4
    """ParallelEnv worker processes"""
    horizon: int = 200
    """episode length (the env's time limit; Pendulum-v1's own is 200)"""
    episodes_per_worker: int = 5
    """whole episodes each worker collects per batch"""
    epochs: int = 10
    """PPO epochs per batch"""
    minibatch: int = 64
    """PPO minibatch size"""
    lr: float = 1e-3
    """Adam learning rate"""
    gamma: float = 0.9
    """discount of GAE"""
    lmbda: float = 0.95
    """λ of GAE"""
    clip: float = 0.2
    """PPO clip range"""
    max_grad_norm: float = 0.5
    """gradient-norm clip"""
    noise_std: float = 20.0
    """std of the oracle's rating noise, in return units"""
    max_queries: int = 100
    """rating budget (the learner's max_queries)"""
    kappa: float = 0.02
    """EPD's query threshold κ (nats)"""
    epsilon: float = 0.5
    """KL bound ε of the surrogate episodic-REPS policy update EPD scores with"""
    eval_episodes: int = 10
    """200-step episodes of the final deterministic policy evaluated on the true reward"""
    torch_threads: int = 1
    """torch threads of the trainer process"""
    seed: int = 0
    """seed of the envs, the networks, the oracle and the GP restarts"""
    step_model: bool = False
    """a StepRewardModel over per-step features (a dense reward) instead of the outcome GP"""
    true_reward: bool = False
    """train on Pendulum's own reward (no reward model, no ratings): the reference run"""


def make_env(
    horizon: int, steps: bool = False, true_reward: bool = False
) -> GymEnv | TransformedEnv:
    """A worker env: Pendulum with the outcome-only transform (no reward model here).

    ``steps``: also record the per-step features ψ_t a StepRewardModel is rated on;
    ``true_reward``: the bare env (its own reward, the reference run).
    """
    env = GymEnv("Pendulum-v1", max_episode_steps=horizon)
    if true_reward:
        return env
    return TransformedEnv(env, ActiveRewardTransform(OUTCOME, step_features=steps or None))


class _MakeEnv:
    """A picklable env factory for the worker processes."""

    def __init__(self, horizon: int, steps: bool = False, true_reward: bool = False) -> None:
        self.horizon = horizon
        self.steps = steps
        self.true_reward = true_reward

    def __call__(self) -> GymEnv | TransformedEnv:
        return make_env(self.horizon, self.steps, self.true_reward)


def build_agent(env: GymEnv | TransformedEnv) -> tuple[ProbabilisticActor, ValueOperator]:
    """A tanh-Gaussian actor (a learned state-independent scale) and a value net (64-64 tanh)."""
    spec = env.action_spec_unbatched
    n_act = spec.shape[-1]
    actor_net = nn.Sequential(
        MLP(out_features=n_act, num_cells=[64, 64], activation_class=nn.Tanh),
        AddStateIndependentNormalScale(n_act, scale_mapping="exp", init_value=0.0),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        spec=spec,
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,
    )
    critic = ValueOperator(
        MLP(out_features=1, num_cells=[64, 64], activation_class=nn.Tanh), in_keys=["observation"]
    )
    env.rollout(3, actor)  # initialise the lazy layers
    critic(env.reset())
    return actor, critic


def evaluate(actor: ProbabilisticActor, episodes: int, seed: int) -> float:
    """Mean true return of the deterministic policy (tanh of the mean) over 200-step episodes."""
    env = GymEnv("Pendulum-v1")  # its own reward and time limit
    env.set_seed(seed)
    returns = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(EVAL_HORIZON, actor)
            returns.append(float(rollout["next", "reward"].sum()))
    env.close()
    return float(torch.tensor(returns).mean())


def main(args: Args) -> dict[str, float]:
    start = time.perf_counter()
    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    factory = _MakeEnv(args.horizon, args.step_model, args.true_reward)
    env = ParallelEnv(args.workers, factory, mp_start_method="fork")
    env.set_seed(args.seed)
    actor, critic = build_agent(env)
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=args.noise_std, seed=args.seed)
    model = (
        StepRewardModel(seed=args.seed)  # ψ_t = (cos θ, sin θ, θ̇, torque): the default features
        if args.step_model
        else arl.GPRewardModel(outcome_dim=3, seed=args.seed)
    )
    learner = arl.ActiveRewardLearner(
        model,
        oracle,
        acquisition=EPD(kappa=args.kappa, epsilon=args.epsilon),
        max_queries=args.max_queries,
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
    advantage = GAE(gamma=args.gamma, lmbda=args.lmbda, value_network=critic, average_gae=False)
    loss_fn = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=args.clip,
        entropy_bonus=False,
        critic_coeff=0.5,
        loss_critic_type="l2",
        normalize_advantage=True,
    )
    optim = torch.optim.Adam(loss_fn.parameters(), lr=args.lr)
    first_return = last_return = float("nan")
    try:
        for i, batch in enumerate(collector):
            if args.true_reward:
                n_episodes = int(batch["next", "done"].sum())
                true_return = float(batch["next", "reward"].sum()) / max(n_episodes, 1)
                shown = f"episodes {n_episodes}"
            else:
                result = relabel(batch, learner, policy_update=policy_update)
                returns = [ep.true_return for ep in result.episodes]
                true_return = float(torch.tensor(returns).mean())
                what = "predicted rating" if args.step_model else "μ at ends"
                rated = float(batch["next", "reward"].sum()) / max(len(returns), 1)
                shown = (
                    f"episodes {len(returns)}  queries {len(result.queries)}  "
                    f"{what} {rated if args.step_model else result.rewards.mean():8.2f}"
                )
            if i == 0:
                first_return = true_return
            last_return = true_return
            with torch.no_grad():
                advantage(batch)
            data = batch.reshape(-1)
            for _ in range(args.epochs):
                for idx in torch.randperm(data.numel()).split(args.minibatch):
                    losses = loss_fn(data[idx])
                    loss = losses["loss_objective"] + losses["loss_critic"]
                    optim.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(loss_fn.parameters(), args.max_grad_norm)
                    optim.step()
            collector.update_policy_weights_()
            print(
                f"iter {i:3d}  frames {(i + 1) * frames:7d}  true return {true_return:9.2f}  "
                f"{shown}  ({time.perf_counter() - start:.0f} s)",
                flush=True,
            )
    finally:
        collector.shutdown()
        if not env.is_closed:
            env.close()
    final = evaluate(actor, args.eval_episodes, args.seed + 1000)
    wall = time.perf_counter() - start
    print(f"final policy: true return {final:.1f} ({args.eval_episodes} episodes, {wall:.0f} s)")
    print(f"queries used: {learner.total_queries} over {learner.iteration} iterations")
    return {
        "first_return": first_return,
        "final_return": last_return,
        "eval_return": final,
        "queries": float(learner.total_queries),
        "iterations": float(learner.iteration),
        "wall_time": wall,
    }


if __name__ == "__main__":
    main(parse_args(Args))
