"""Imports of optional dependencies that fail with the ``pip install`` hint of their extra.

:func:`require` imports one module; :func:`optional_imports` wraps a block of (static)
imports. Both raise :class:`~arl_wrappers.errors.DependencyNotInstalled` naming the
missing module and the extra that installs it, chaining the original ImportError.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Iterator
from types import ModuleType

from arl_wrappers.errors import DependencyNotInstalled

__all__ = ["GYM_EXTRAS", "optional_imports", "require"]

#: distribution names (``pip install NAME``) of modules whose import name differs
_DISTRIBUTIONS = {
    "stable_baselines3": "stable-baselines3",
    "imageio_ffmpeg": "imageio-ffmpeg",
    "gymnasium_robotics": "gymnasium-robotics",
}
#: gymnasium is not a core dependency; each of these extras installs it
GYM_EXTRAS = ("sb3", "torchrl", "envs")


def _extras(extra: str | tuple[str, ...]) -> tuple[str, ...]:
    extras = (extra,) if isinstance(extra, str) else tuple(extra)
    if not extras or not all(isinstance(e, str) and e for e in extras):
        raise ValueError(f"extra: expected an extra name or a tuple of them, got {extra!r}")
    return extras


def _error(
    exc: ImportError, wanted: str | None, extras: tuple[str, ...], feature: str | None
) -> DependencyNotInstalled:
    """The DependencyNotInstalled for ``exc`` (raised importing ``wanted``, if known)."""
    missing = exc.name
    absent = (
        isinstance(exc, ModuleNotFoundError)
        and missing is not None
        and (wanted is None or wanted == missing or wanted.startswith(missing + "."))
    )
    subject = (missing if absent else wanted or missing) or "?"
    top = subject.split(".")[0]
    dist = _DISTRIBUTIONS.get(top, top)
    why = "which is not installed" if absent else f"which cannot be imported ({exc})"
    hint = f"pip install 'arl-wrappers[{extras[0]}]'"
    if len(extras) > 1:
        hint += f" ({dist} is also in the extras {', '.join(extras[1:])})"
    return DependencyNotInstalled(
        f"{subject}: {feature or 'this'} needs {dist}, {why}: {hint}",
        module=subject,
        extras=extras,
    )


def require(module: str, extra: str | tuple[str, ...], *, feature: str | None = None) -> ModuleType:
    """Import ``module`` (a dotted name) or fail with the extra that installs it.

    Args:
        module: e.g. ``"tensordict"`` or ``"imageio.v2"``.
        extra: the ``arl-wrappers`` extra that installs it (``"ui"``), or a tuple of
            extras, the suggested one first.
        feature: what needs it, for the message (e.g. ``"the rating page"``).

    Returns:
        The imported module.

    Raises:
        DependencyNotInstalled: ``module`` (or something it imports) cannot be
            imported; the message starts with the missing module's name and ends with
            ``pip install 'arl-wrappers[extra]'``; the ImportError is chained.
    """
    extras = _extras(extra)
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise _error(exc, module, extras, feature) from exc


@contextlib.contextmanager
def optional_imports(extra: str | tuple[str, ...], *, feature: str | None = None) -> Iterator[None]:
    """A block of imports of the ``extra``; an ImportError becomes DependencyNotInstalled.

    Example::

        with optional_imports("torchrl", feature="arl_wrappers.torchrl"):
            from tensordict import TensorDictBase
    """
    extras = _extras(extra)
    try:
        yield
    except DependencyNotInstalled:
        raise
    except ImportError as exc:
        raise _error(exc, None, extras, feature) from exc
