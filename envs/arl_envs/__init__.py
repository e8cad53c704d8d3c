"""The paper's tasks (Daniel et al.) as MuJoCo Gymnasium envs, registered as ``arl/...``.

Why the name ``arl_envs``: the source lives in the repository's top-level ``envs/``
folder, but a top-level import package called ``envs`` would collide with the many
other projects (and scripts' working directories) that have an ``envs`` package or
folder of their own; ``arl_envs`` is unambiguous once installed.

Each task comes in two views:

- a **step-based** env (joint position targets per control step, for SB3 / TorchRL
  agents), and
- an **episodic** env (one step = one rollout whose action is the DMP parameter vector
  ``omega``, for REPS), built from the step-based one by
  :class:`arl_wrappers.policy_search.episodic.EpisodicDMPEnv`.

Both put the outcome features ``phi(tau)`` in ``info["outcome"]`` at the end of an
episode; the true reward of the programmed expert is a plain function of the outcome in
each task's module (e.g. :func:`arl_envs.five_link.true_reward`).

Registered ids (importing this package registers them)::

    arl/FiveLinkReach-v0            step-based five-link reaching (section 6.1)
    arl/FiveLinkReachEpisodic-v0    its episodic DMP view (omega: 100 parameters)
    arl/ViaPoint1-v0                step-based via-point task, one via point (6.1.5)
    arl/ViaPoint1Episodic-v0        its episodic DMP view (omega: 20 parameters)
    arl/ViaPoint2-v0                step-based via-point task, two via points (6.1.5)
    arl/ViaPoint2Episodic-v0        its episodic DMP view (omega: 20 parameters)
    arl/PendulumSwingUp-v0          step-based pendulum swing-up (6.2.4)
    arl/PendulumSwingUpEpisodic-v0  its episodic DMP view (omega: 10 parameters)
    arl/GraspBox-v0                 episodic grasping of a box (6.3; omega: 15 finger joints)
    arl/GraspPestle-v0              episodic grasping of a pestle (6.3.2, same hand and outcome)
    arl/GraspBoxStep-v0             step-based view of GraspBox (finger targets every 40 ms)
    arl/GraspPestleStep-v0          step-based view of GraspPestle

Gymnasium 1.x has no plugin (entry-point) discovery any more, so ``gym.make`` needs the
package imported first -- ``import arl_envs`` -- or the module-prefixed id
``gym.make("arl_envs:arl/FiveLinkReach-v0")``, which imports it for you.

Rendering (``render_mode="rgb_array"``) without a display: install ``libosmesa6`` and set
``MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa`` before ``mujoco`` is first imported.
"""

from __future__ import annotations

from arl_wrappers._optional import optional_imports

with optional_imports("envs", feature="arl_envs (the paper's MuJoCo tasks)"):
    import gymnasium as gym
    import mujoco  # noqa: F401  (every task needs it: fail here, with the install hint)

from arl_envs.five_link import FiveLinkReachEnv, FiveLinkReachEpisodicEnv

__all__ = [
    "ENV_IDS",
    "FiveLinkReachEnv",
    "FiveLinkReachEpisodicEnv",
    "register_envs",
]

#: Registered env ids -> (entry point, max_episode_steps).
ENV_IDS: dict[str, tuple[str, int | None]] = {
    "arl/FiveLinkReach-v0": ("arl_envs.five_link:FiveLinkReachEnv", 100),
    "arl/FiveLinkReachEpisodic-v0": ("arl_envs.five_link:FiveLinkReachEpisodicEnv", None),
    "arl/ViaPoint1-v0": ("arl_envs.via_points:ViaPoint1Env", 100),
    "arl/ViaPoint1Episodic-v0": ("arl_envs.via_points:ViaPoint1EpisodicEnv", None),
    "arl/ViaPoint2-v0": ("arl_envs.via_points:ViaPoint2Env", 100),
    "arl/ViaPoint2Episodic-v0": ("arl_envs.via_points:ViaPoint2EpisodicEnv", None),
    "arl/PendulumSwingUp-v0": ("arl_envs.pendulum:PendulumSwingUpEnv", 250),
    "arl/PendulumSwingUpEpisodic-v0": ("arl_envs.pendulum:PendulumSwingUpEpisodicEnv", None),
    "arl/GraspBox-v0": ("arl_envs.grasping:GraspBoxEnv", None),
    "arl/GraspPestle-v0": ("arl_envs.grasping:GraspPestleEnv", None),
    "arl/GraspBoxStep-v0": ("arl_envs.grasping:GraspBoxStepEnv", 44),
    "arl/GraspPestleStep-v0": ("arl_envs.grasping:GraspPestleStepEnv", 44),
}


def register_envs() -> None:
    """Register every id of :data:`ENV_IDS` with Gymnasium (idempotent)."""
    for env_id, (entry_point, max_steps) in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=max_steps)


register_envs()
