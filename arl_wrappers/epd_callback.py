"""The SB3 callback under its design-card name: :mod:`arl_wrappers.sb3` holds it."""

from arl_wrappers.sb3 import ActiveRewardCallback, EpisodeEnd

__all__ = ["ActiveRewardCallback", "EpisodeEnd"]
