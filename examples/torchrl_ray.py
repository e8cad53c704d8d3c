"""TorchRL PPO on Pendulum-v1 with rollouts on a Ray cluster and a learned reward.

The env workers are Ray actors (TorchRL's ``RayCollector``, built by
:func:`arl_wrappers.torchrl_ray.ray_collector`): each runs Pendulum inside an
:class:`arl_wrappers.torchrl.ActiveRewardTransform` in the *outcome-only* mode, which
writes the outcome o — here the final observation (cos θ, sin θ, θ̇) — and the env's own
return at every episode end and sets the reward to 0. This process (the trainer)
holds the reward model, the ratings store and the rater: once per batch
:func:`arl_wrappers.torchrl.relabel` hands the batch's finished episodes to the
learner (EPD picks the few worth rating) and writes μ(o) at the episode ends; GAE and
a few clipped-PPO epochs run on it, and ``collector.update_policy_weights_()`` sends
the new actor weights to the workers.

With ``--step-model true`` the reward model is a :class:`arl_wrappers.StepRewardModel`
over per-step features ψ_t (the workers' transforms record Pendulum's default
``FlatStepFeatures`` with ``step_features=True``), and ``relabel`` writes a dense
reward μ_f(ψ_t) at every step instead of μ(o) at the episode ends.

Raters: ``--oracle noisy`` (default, unattended) is :class:`arl_wrappers.NoisyOracle`
on the true return (σ = ``--noise-std``); ``--oracle web`` puts the queried episodes on
the rating page (:class:`arl_wrappers.ui.WebOracle`, served by this process: on a
cluster, the head node) with their outcome numbers (no video: a TorchRL batch holds no
replay of the episode), ratings 0-100 committed to ``--store`` (a restart with the
same ``--store`` and ``--seed`` reloads them).

Each batch holds whole episodes (``frames_per_batch`` = workers × episodes per worker ×
horizon), so every episode is rated and rewarded in the batch it ends in. PPO settings
as in ``examples/torchrl_ppo.py`` (GAE γ 0.9 λ 0.95, clip 0.2, Adam 1e-3, minibatches
of 64, separate 64-64 tanh actor and critic).

Measured (seed 0, a local Ray on a 2-core CPU shared with another job): ``--iterations
10 --workers 2 --episodes-per-worker 5`` (20,000 frames) took 108 s with 14 ratings;
the batches' true return stayed near the initial policy's −1250 (too few frames for PPO
on this sparse final-state reward; ``examples/torchrl_ppo.py`` runs 100,000).

Run: ``python examples/torchrl_ray.py`` (a local Ray instance; ``--num-cpus 2`` to cap
it), on a cluster ``python examples/torchrl_ray.py --address auto --workers 8`` on the
head node (``docs/ray.md``); a quick wiring check: ``--iterations 2 --horizon 10
--epochs 1 --workers 1``.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.envs import ExplorationType, GymEnv, TransformedEnv, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

import arl_wrappers as arl
from arl_wrappers.acquisition import EPD, REPSPolicyUpdate
from arl_wrappers.args import parse_args
from arl_wrappers.torchrl import relabel
from arl_wrappers.torchrl_ray import OutcomeEnvFactory, ray_collector

#: o = the final observation (cos θ, sin θ, θ̇) of a Pendulum-v1 episode.
OUTCOME = slice(0, 3)
OUTCOME_NAMES = ["final cos(angle)", "final sin(angle)", "final angular velocity (rad/s)"]
#: Pendulum-v1's own time limit: the evaluation's episode length.
EVAL_HORIZON = 200


@dataclass
class Args:
    """TorchRL PPO on Pendulum-v1 with Ray rollouts and a learned reward."""

    iterations: int = 25
    """collected batches (one learner iteration and one PPO update each)"""
    workers: int = 2
    """Ray workers (remote collectors, one env each)"""
    address: str = ""
    """Ray cluster address ("auto": the cluster this node joined; "": a local Ray)"""
    num_cpus: int = 0
    """local Ray only: CPUs it may use (0: all)"""
    worker_logs: bool = False
    """show the Ray workers' output here (each line prefixed by TorchRL's long collector repr)"""
    horizon: int = 200
    """episode length (the env's time limit; Pendulum-v1's own is 200)"""
    episodes_per_worker: int = 10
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
    oracle: str = "noisy"
    """who rates: "noisy" (programmed, unattended) or "web" (a person on the rating page)"""
    store: str = ""
    """the ratings' SQLite store ("": none for noisy, results/torchrl_ray/ratings.db for web)"""
    host: str = "127.0.0.1"
    """web: the address the page binds (loopback: reach it through an SSH tunnel)"""
    port: int = 8000
    """web: the page's port"""
    allow_remote: bool = False
    """web: allow a non-loopback --host, e.g. 0.0.0.0 (whoever has the URL can rate)"""
    noise_std: float = 20.0
    """noisy: std of the oracle's rating noise, in return units"""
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
    """seed of the envs (worker i: seed + i), the networks, the oracle and the GP"""
    step_model: bool = False
    """a StepRewardModel over per-step features (a dense reward) instead of the outcome GP"""


def build_agent(env: TransformedEnv) -> tuple[ProbabilisticActor, ValueOperator]:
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
    env.rollout(3, actor)  # initialise the lazy layers (before the actor is sent to the workers)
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


def make_oracle(args: Args, store: arl.RatingStore | None) -> Any:
    """The programmed noisy rater, or the rating page served by this (the trainer's) process."""
    if args.oracle == "noisy":
        return arl.NoisyOracle(lambda ep: ep.true_return, noise_std=args.noise_std, seed=args.seed)
    if args.oracle != "web":
        raise SystemExit(f"--oracle: expected 'noisy' or 'web', got {args.oracle!r}")
    from arl_wrappers.ui import WebOracle

    return WebOracle(
        store,
        rating_range=(0, 100),
        rating_step=1,
        host=args.host,
        port=args.port,
        allow_remote=args.allow_remote,
        outcome_names=OUTCOME_NAMES,
        title="Rate the pendulum's final state (upright and still is best)",
    )


def main(args: Args) -> dict[str, float]:
    start = time.perf_counter()
    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    pendulum = functools.partial(GymEnv, "Pendulum-v1", max_episode_steps=args.horizon)
    local_env = OutcomeEnvFactory(pendulum, OUTCOME)()  # the workers' env, here for the specs
    actor, critic = build_agent(local_env)
    local_env.close()
    path = args.store or ("results/torchrl_ray/ratings.db" if args.oracle == "web" else "")
    store = None
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        store = arl.RatingStore(path, run_id=f"torchrl_ray-{args.seed}")
    oracle = make_oracle(args, store)
    model = (
        arl.StepRewardModel(seed=args.seed)  # ψ_t = (cos θ, sin θ, θ̇, torque)
        if args.step_model
        else arl.GPRewardModel(outcome_dim=3, seed=args.seed)
    )
    learner = arl.ActiveRewardLearner(
        model,
        oracle,
        acquisition=EPD(kappa=args.kappa, epsilon=args.epsilon),
        max_queries=args.max_queries,
        store=store,
        resume=store is not None,  # a restart with the same --store and --seed reloads them
    )
    if learner.total_queries:
        print(f"{learner.total_queries} ratings reloaded from {path}")
    if hasattr(oracle, "start"):
        oracle.start()  # prints the page's URL (token included) before the first query
    policy_update = REPSPolicyUpdate(args.epsilon)
    frames = args.workers * args.horizon * args.episodes_per_worker
    ray_init: dict[str, Any] = {"log_to_driver": args.worker_logs}
    if not args.address and args.num_cpus > 0:
        ray_init["num_cpus"] = args.num_cpus
    collector = ray_collector(
        pendulum,
        OUTCOME,
        frames_per_batch=frames,
        num_workers=args.workers,
        policy=actor,
        total_frames=frames * args.iterations,
        address=args.address or None,
        ray_init=ray_init,
        seed=args.seed,
        transform_kwargs={"step_features": True} if args.step_model else None,
        collector_kwargs={"auto_register_policy_transforms": False},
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
        for i, batch in enumerate(collector):  # (workers, frames / workers)
            result = relabel(batch, learner, policy_update=policy_update)
            # step model: result.rewards holds each episode's predicted rating
            true_return = float(torch.tensor([ep.true_return for ep in result.episodes]).mean())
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
            collector.update_policy_weights_()  # the trained actor to every worker
            print(
                f"iter {i:3d}  frames {(i + 1) * frames:7d}  true return {true_return:9.2f}  "
                f"episodes {len(result.episodes)}  queries {len(result.queries)}  "
                f"predicted rating {result.rewards.mean():8.2f}  "
                f"({time.perf_counter() - start:.0f} s)",
                flush=True,
            )
    finally:
        collector.shutdown()
        if hasattr(oracle, "close"):
            oracle.close()
        if store is not None:
            store.close()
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
