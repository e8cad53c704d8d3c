"""Error classes of arl_wrappers.

Every error raised at the public boundary derives from :class:`ARLError`, and its
message names the offending argument and what was expected, e.g.::

    ShapeError: outcomes: expected shape (N, 5), got (3, 4)
"""

from __future__ import annotations

__all__ = [
    "ARLError",
    "ConfigurationError",
    "DependencyNotInstalled",
    "NotFittedError",
    "RatingRangeError",
    "ShapeError",
    "StoreError",
    "ValueRangeError",
]


class ARLError(Exception):
    """Base class of every error raised by arl_wrappers."""


class ShapeError(ARLError, ValueError):
    """An array argument has the wrong number of dimensions or the wrong size."""


class ValueRangeError(ARLError, ValueError):
    """A value is NaN/inf, empty, or outside its allowed range."""


class RatingRangeError(ValueRangeError):
    """A rating lies outside the declared rating range."""


class ConfigurationError(ARLError, ValueError):
    """Constructor arguments that do not fit together (unknown strategy, bad type)."""


class NotFittedError(ARLError, RuntimeError):
    """An operation needs data or fitted hyper-parameters that are not there yet."""


class StoreError(ARLError, RuntimeError):
    """The rating store cannot be opened, written or read consistently."""


class DependencyNotInstalled(ARLError, ImportError):
    """An optional dependency (an extra such as ``sb3`` or ``ui``) is missing.

    Attributes:
        module: the module that could not be imported (also ``name``), or None.
        extras: the extras of ``arl-wrappers`` that install it (the first is the one
            the message suggests), or ``()``.
    """

    def __init__(
        self, *args: object, module: str | None = None, extras: tuple[str, ...] = ()
    ) -> None:
        super().__init__(*args, name=module)
        self.module = module
        self.extras = tuple(extras)

    @property
    def extra(self) -> str | None:
        """The extra the message suggests (``pip install 'arl-wrappers[extra]'``)."""
        return self.extras[0] if self.extras else None
