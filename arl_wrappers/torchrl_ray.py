"""Rollouts on a Ray cluster: TorchRL's ``RayCollector`` with outcome-only env workers.

Import it explicitly (``from arl_wrappers.torchrl_ray import ray_collector``;
``import arl_wrappers`` imports neither Ray nor TorchRL). The module needs TorchRL;
it imports Ray only inside :func:`ray_collector`, so :class:`OutcomeEnvFactory` also
serves ``MultiSyncCollector`` workers without Ray. The remote workers' envs carry an
:class:`~arl_wrappers.torchrl.ActiveRewardTransform` in the outcome-only mode; the
learner, its store and the rating page stay in the trainer process, which relabels
each batch with :func:`arl_wrappers.torchrl.relabel`. Set-up and rationale:
``docs/ray.md``.
"""

from __future__ import annotations

import numbers
import sys
from collections.abc import Callable, Mapping
from types import ModuleType
from typing import TYPE_CHECKING, Any

from arl_wrappers._optional import require
from arl_wrappers._validation import MAX_SEED, check_flag, check_int
from arl_wrappers.errors import ARLError, ConfigurationError, DependencyNotInstalled
from arl_wrappers.outcomes import OutcomeFn
from arl_wrappers.torchrl import ActiveRewardTransform, EntryIndex, _index_len

if TYPE_CHECKING:
    from torchrl.collectors.distributed import RayCollector
    from torchrl.envs import EnvBase, TransformedEnv


__all__ = ["OutcomeEnvFactory", "ray_collector"]

#: RayCollector arguments that :func:`ray_collector` sets itself
_RESERVED = frozenset(
    {
        "create_env_fn",
        "policy",
        "frames_per_batch",
        "total_frames",
        "num_collectors",
        "sync",
        "ray_init_config",
        "remote_configs",
    }
)
#: what each remote worker reserves on its node unless ``worker_options`` says otherwise
DEFAULT_WORKER_OPTIONS: dict[str, Any] = {"num_cpus": 1}


def _check_seed(seed: Any) -> int | None:
    """``seed`` as an int in ``[0, MAX_SEED]`` or None (ConfigurationError naming it)."""
    return check_int(seed, "seed", 0, MAX_SEED, optional=True)


def _check_index(index: EntryIndex, key: Any, observation_spec: Any) -> None:
    """Refuse an outcome index that selects nothing of, or reaches past, the flattened
    final observation ``key`` of ``observation_spec`` (in the trainer, before a worker
    starts)."""
    if key not in observation_spec.keys(True, True):
        return  # ActiveRewardTransform names observation_keys for this one
    shape = tuple(observation_spec[key].shape[len(observation_spec.shape) :])
    _index_len(index, key, shape, where="env_maker()'s env")


def _check_against_env(
    env_maker: Callable[[], EnvBase],
    outcome_fn: OutcomeFn | EntryIndex | None,
    transform_kwargs: Mapping[str, Any],
) -> None:
    """Build one env with ``env_maker()`` in the trainer, resolve a fresh transform's
    specs on it as each worker will (the outcome length d, the step features' p), and
    close it: an outcome that does not fit the env fails here, with an ARLError naming
    the argument, not in a remote worker."""
    from torchrl.envs import EnvBase, TransformedEnv

    try:
        base = env_maker()
    except Exception as exc:
        raise ConfigurationError(
            f"env_maker: building one env in the trainer (to check outcome_fn against its "
            f"observation spec) failed with {type(exc).__name__}: {exc}; pass "
            "check_env=False if the env can only be built on the workers"
        ) from exc
    try:
        if not isinstance(base, EnvBase):
            raise ConfigurationError(
                f"env_maker: expected a callable returning a TorchRL env, it returned {base!r}"
            )
        transform = ActiveRewardTransform(outcome_fn, **transform_kwargs)
        if transform.final_index is not None:
            _check_index(
                transform.final_index, transform.observation_keys[0], base.observation_spec
            )
        env = TransformedEnv(base, transform)
        try:
            env.observation_spec  # noqa: B018 - resolves d (and p) as a worker does
        except ARLError:
            raise
        except Exception as exc:
            raise ConfigurationError(
                f"outcome_fn: {outcome_fn!r} does not fit the observation spec of "
                f"env_maker()'s env ({type(exc).__name__}: {exc})"
            ) from exc
    finally:
        close = getattr(base, "close", None)
        if callable(close):
            close()


class OutcomeEnvFactory:
    """A picklable env maker for collector workers: ``env_maker()`` inside a
    ``TransformedEnv`` with an outcome-only :class:`~arl_wrappers.torchrl.ActiveRewardTransform`.

    Args:
        env_maker: ``() -> EnvBase``, run in each worker (with Ray: on its node). It and
            ``outcome_fn`` must pickle (Ray uses cloudpickle: module-level functions,
            ``functools.partial(GymEnv, "Pendulum-v1")``, the extractors of
            :mod:`arl_wrappers.outcomes`).
        outcome_fn: the transform's outcome function ``fn(traj) -> (d,)``, an index into
            the final observation, or None (outcome = the mean step features; needs
            ``step_features``).
        seed: ``env.set_seed(seed)`` on each new env, before anything resets it: an int
            in ``[0, MAX_SEED]`` (``2**32 - 1``, as the library's other seeds); None: the
            env's own seeding.
        check_env: build one env with ``env_maker()`` here, in the trainer, to check the
            outcome against its observation spec (then close it); False where the env
            can only be built on the workers (then only the arguments themselves are
            checked here).
        **transform_kwargs: further :class:`~arl_wrappers.torchrl.ActiveRewardTransform`
            arguments (``outcome_dim``, ``observation_keys``, ``step_features=True``, ...);
            ``learner`` is refused: the reward model lives in the trainer.

    The transform is built once here, so that bad arguments fail in the trainer and not
    in a remote worker; with ``check_env`` also one env, so that an outcome index past
    the observation's end (or selecting nothing), an observation key the env lacks, or
    an outcome function whose stated length (``dim`` / ``output_dim``) does not fit it
    fails here too. What a callable outcome function returns is checked only where it
    runs, at each episode end in the worker. Each call builds a fresh env and a fresh
    transform.

    Raises:
        ConfigurationError: an argument is invalid (the message names it).
        ShapeError: the outcome lengths disagree (``outcome_dim`` and the function's).
    """

    def __init__(
        self,
        env_maker: Callable[[], EnvBase],
        outcome_fn: OutcomeFn | EntryIndex | None = None,
        *,
        seed: int | None = None,
        check_env: bool = True,
        **transform_kwargs: Any,
    ) -> None:
        seed = _check_seed(seed)
        check_env = check_flag(check_env, "check_env")
        if not callable(env_maker):
            raise ConfigurationError(
                f"env_maker: expected a callable returning a TorchRL env, got {env_maker!r}"
            )
        if "learner" in transform_kwargs:
            raise ConfigurationError(
                "transform_kwargs: 'learner' is not allowed in a worker's transform (the "
                "workers compute outcomes only; keep the learner in the trainer and call "
                "arl_wrappers.torchrl.relabel on each batch)"
            )
        ActiveRewardTransform(outcome_fn, **transform_kwargs)  # checks the arguments
        if check_env:
            _check_against_env(env_maker, outcome_fn, transform_kwargs)
        self.env_maker = env_maker
        self.outcome_fn = outcome_fn
        self.seed = seed
        self.transform_kwargs = dict(transform_kwargs)

    def __call__(self) -> TransformedEnv:
        """A new env with its own outcome-only transform (seeded when ``seed`` is set)."""
        from torchrl.envs import TransformedEnv

        env = TransformedEnv(
            self.env_maker(), ActiveRewardTransform(self.outcome_fn, **self.transform_kwargs)
        )
        if self.seed is not None:
            env.set_seed(self.seed)
        return env

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.env_maker!r}, outcome={self.outcome_fn!r})"


def _import_ray() -> ModuleType:
    try:
        return require("ray", "ray", feature="arl_wrappers.torchrl_ray (Ray rollouts)")
    except DependencyNotInstalled as exc:
        raise DependencyNotInstalled(
            f'{exc} (in a source checkout: pip install -e ".[ray]")',
            module=exc.module,
            extras=exc.extras,
        ) from exc.__cause__


def ray_collector(
    env_maker: Callable[[], EnvBase],
    outcome_fn: OutcomeFn | EntryIndex | None,
    *,
    frames_per_batch: int,
    num_workers: int = 1,
    policy: Callable[[Any], Any] | None = None,
    total_frames: int | None = None,
    address: str | None = None,
    ray_init: Mapping[str, Any] | None = None,
    transform_kwargs: Mapping[str, Any] | None = None,
    worker_options: Mapping[str, Any] | None = None,
    sync: bool = True,
    seed: int | None = None,
    check_env: bool = True,
    **kwargs: Any,
) -> RayCollector:
    """A ``torchrl.collectors.distributed.RayCollector`` whose remote envs compute outcomes.

    Args:
        env_maker: ``() -> EnvBase``, built in each remote worker (see
            :class:`OutcomeEnvFactory` for what pickles).
        outcome_fn: the outcome function of the workers' transforms (or an index into
            the final observation; None with ``step_features``).
        frames_per_batch: frames (env steps) per yielded batch, all workers together;
            with ``sync`` it must split evenly over ``num_workers``. For whole episodes
            in every batch, make ``frames_per_batch / num_workers`` a multiple of the
            episode length.
        num_workers: remote collectors (Ray actors), one env each.
        policy: the trainer's policy (a ``TensorDictModule`` / ``nn.Module``), copied to
            each worker; None: TorchRL's random policy. After training on a batch call
            ``collector.update_policy_weights_()`` to send the new weights.
        total_frames: stop after this many frames; None: endless (break out of the loop).
        address: the Ray cluster to connect to (``"auto"``, ``"HEAD_IP:6379"``); None:
            Ray's default (``RAY_ADDRESS``, else a new local instance). Used only when
            Ray is not initialised yet in this process.
        ray_init: further ``ray.init`` keywords (e.g. ``num_cpus``, ``runtime_env``).
        transform_kwargs: further ActiveRewardTransform arguments (no ``learner``).
        worker_options: ``ray.remote`` options of each worker (default
            ``{"num_cpus": 1}``; e.g. ``{"num_cpus": 1, "scheduling_strategy": "SPREAD"}``).
        sync: True: each batch stacks one sub-batch per worker, shape
            ``(num_workers, frames_per_batch // num_workers)``; False: each batch is one
            worker's ``(frames_per_batch,)``, first ready first served.
        seed: worker i's env is seeded with ``seed + i`` when it is built, before the
            worker's first reset (``collector.set_seed`` later would re-seed under the
            running collector: see ``docs/ray.md``): an int >= 0 with
            ``seed + num_workers - 1 <= MAX_SEED`` (``2**32 - 1``), or None.
        check_env: build one env with ``env_maker()`` in the trainer (before any worker
            starts) to check the outcome against its observation spec, then close it
            (see :class:`OutcomeEnvFactory`); False where the env can only be built on
            the workers.
        **kwargs: passed on to ``RayCollector`` (``exploration_type``,
            ``collector_kwargs`` of the workers' inner collectors, ...); not
            ``max_frames_per_traj``, which ends episodes after the workers' transform
            (limit them in ``env_maker``: ``max_episode_steps``, a ``StepCounter``
            before the transform).

    Returns:
        The RayCollector. Iterate it in the trainer and call
        ``relabel(batch, learner)`` on each batch; ``collector.shutdown()`` at the end.
        If the collector started Ray (it was not initialised), Ray stops with it.

    Raises:
        ConfigurationError: an argument is invalid (the message names it).
        ShapeError: the outcome lengths disagree (``outcome_dim`` and the function's).
        DependencyNotInstalled: Ray (or TorchRL) is not installed.
    """
    for name, value in (
        ("transform_kwargs", transform_kwargs),
        ("ray_init", ray_init),
        ("worker_options", worker_options),
    ):
        if value is not None and not isinstance(value, Mapping):
            raise ConfigurationError(f"{name}: expected a dict or None, got {value!r}")
    limit = kwargs.get("max_frames_per_traj")
    if isinstance(limit, numbers.Real) and not isinstance(limit, bool) and limit > 0:
        raise ConfigurationError(
            "max_frames_per_traj: ends episodes after the workers' ActiveRewardTransform, "
            "which writes no outcome for them (relabel refuses those ends); limit the "
            "episodes in env_maker instead (GymEnv(..., max_episode_steps=T), or a "
            "StepCounter(T) before the transform)"
        )
    num_workers = check_int(num_workers, "num_workers")
    seed = _check_seed(seed)
    if seed is not None and seed + num_workers - 1 > MAX_SEED:
        raise ConfigurationError(
            f"seed: worker i's env is seeded with seed + i, so with num_workers="
            f"{num_workers} expected an int in [0, {MAX_SEED - num_workers + 1}] (the "
            f"largest seed is {MAX_SEED}), got {seed}"
        )
    check_env = check_flag(check_env, "check_env")
    factories = [  # (the env check runs once, below, after the cheap checks)
        OutcomeEnvFactory(
            env_maker,
            outcome_fn,
            seed=None if seed is None else seed + i,
            check_env=False,
            **dict(transform_kwargs or {}),
        )
        for i in range(num_workers)
    ]
    frames_per_batch = check_int(frames_per_batch, "frames_per_batch")
    if total_frames is not None:
        total_frames = check_int(total_frames, "total_frames")
    if not isinstance(sync, bool):
        raise ConfigurationError(f"sync: expected True or False, got {sync!r}")
    if sync and frames_per_batch % num_workers:
        raise ConfigurationError(
            f"frames_per_batch: {frames_per_batch} frames do not split evenly over "
            f"num_workers={num_workers} (sync=True collects frames_per_batch / num_workers "
            "from each worker)"
        )
    if address is not None and (not isinstance(address, str) or not address):
        raise ConfigurationError(f"address: expected a Ray address string or None, got {address!r}")
    init = dict(ray_init or {})
    if address is not None:
        if init.get("address") not in (None, address):
            raise ConfigurationError(
                f"address: {address!r} disagrees with ray_init['address']={init['address']!r}"
            )
        init["address"] = address
    clash = sorted(_RESERVED & kwargs.keys())
    if clash:
        raise ConfigurationError(
            f"{', '.join(clash)}: set by ray_collector itself (use its own "
            "arguments: env_maker, policy, frames_per_batch, total_frames, num_workers, "
            "sync, address / ray_init, worker_options)"
        )
    ray = _import_ray()
    if ray.is_initialized() and init:
        raise ConfigurationError(
            "address / ray_init: Ray is already initialised in this process, so they would "
            "be ignored; leave them None (the collector uses the running Ray) or call "
            "ray.shutdown() first"
        )
    if check_env:
        _check_against_env(env_maker, outcome_fn, dict(transform_kwargs or {}))
    from torchrl.collectors.distributed import RayCollector

    collector = RayCollector(
        factories,
        policy=policy,
        frames_per_batch=frames_per_batch,
        total_frames=sys.maxsize if total_frames is None else total_frames,
        sync=sync,
        ray_init_config=init,
        remote_configs=dict(DEFAULT_WORKER_OPTIONS if worker_options is None else worker_options),
        **kwargs,
    )
    try:
        import torch.nn as nn

        if isinstance(policy, nn.Module):
            # connects TorchRL's weight sync now (else it warns on the first batch)
            collector.update_policy_weights_()
    except BaseException:
        collector.shutdown()
        raise
    return collector
