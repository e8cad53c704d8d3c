"""Checks at the public boundary; each raises an ARLError that names the argument."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError

__all__ = [
    "DECIMAL_TEXT",
    "DEFAULT_MAX_PAIRS",
    "MAX_ABS",
    "MAX_SEED",
    "as_matrix",
    "as_vector",
    "check_effort",
    "check_finite_scalar",
    "check_flag",
    "check_int",
    "check_labels",
    "check_max_pairs",
    "check_max_abs",
    "check_name",
    "check_positive",
    "check_probability",
    "is_int",
    "parse_decimal",
    "refuse_non_real",
]

#: Largest |outcome| and |rating| accepted (see the reward model's docstring): squares
#: stay <= 1e200, so sums of squares over many rows and their products with the
#: hyper-parameters stay finite in float64. Defined here, below ``answers`` and
#: ``model_state`` (which re-exports it), so that neither imports the other for it.
MAX_ABS = 1e100
#: The largest seed value (every seeded component, SB3's ``np.random.seed`` included,
#: accepts 0 .. 2**32 - 1).
MAX_SEED: int = 2**32 - 1

_NUMERIC_KINDS = frozenset("biuf")  # bool, signed/unsigned int, float


def _check_kind(value: Any, name: str) -> None:
    """Refuse inputs that NumPy would silently turn into numbers (or garbage).

    Strings (``"1.5"`` would parse), complex numbers (the imaginary part would be
    dropped), datetimes and ``None`` (which would become NaN) are not numbers here.
    """
    if value is None:
        raise ValueRangeError(f"{name}: expected numbers, got None")
    if isinstance(value, str | bytes):
        raise ValueRangeError(f"{name}: expected numbers, got {type(value).__name__}")
    if isinstance(value, np.ndarray):
        arr = value
    else:
        try:
            arr = np.asarray(value)
        except Exception:  # ragged/odd input: the float64 conversion reports it
            return
    kind = arr.dtype.kind
    if kind in _NUMERIC_KINDS:
        return
    if kind == "O":
        for item in arr.flat:
            if item is None or isinstance(item, str | bytes | complex | np.complexfloating):
                raise ValueRangeError(
                    f"{name}: expected numbers, got an entry of type {type(item).__name__}"
                )
        return
    raise ValueRangeError(f"{name}: expected numbers, got an array of dtype {arr.dtype}")


#: the floating tensor dtypes NumPy holds (others, e.g. bfloat16, go through float64)
_NUMPY_FLOATS = (torch.float16, torch.float32, torch.float64)


def _tensor_numpy(value: torch.Tensor) -> np.ndarray:
    """A tensor's values as a CPU NumPy array (detached); floating dtypes NumPy has no
    type for (bfloat16, float8) are cast to float64 first, exactly."""
    value = value.detach()
    if value.is_floating_point() and value.dtype not in _NUMPY_FLOATS:
        value = value.to(torch.float64)
    return value.cpu().numpy()


def _to_numpy(value: Any, name: str) -> np.ndarray:
    """``value`` as a float64 array (kinds checked, see :func:`_check_kind`).

    A floating tensor of a dtype NumPy has no type for (bfloat16, float8) is read
    exactly as float64. The array may be the caller's own float64 array, but never a
    read-only one (``np.frombuffer``, a ``mode="r"`` memmap, ``flags.writeable=False``):
    that is copied, as torch would warn about wrapping it.
    """
    if isinstance(value, torch.Tensor):
        if value.is_complex():
            raise ValueRangeError(f"{name}: expected real numbers, got a {value.dtype} tensor")
        value = _tensor_numpy(value)
    _check_kind(value, name)
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueRangeError(f"{name}: expected numbers, got {type(value).__name__}") from exc
    if not arr.flags.writeable:
        arr = arr.copy()
    return arr


def check_max_abs(arr: np.ndarray, name: str, max_abs: float | None) -> None:
    """Refuse finite entries with ``|value| > max_abs`` (no check when None)."""
    if max_abs is None or arr.size == 0:
        return
    largest = float(np.max(np.abs(arr)))
    if largest > max_abs:
        raise ValueRangeError(f"{name}: expected |values| <= {max_abs:.3g}, got {largest:.3g}")


def _check_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ValueRangeError(f"{name}: expected finite values, got {bad} NaN/inf entries")


def as_matrix(
    value: Any,
    name: str,
    dim: int | None = None,
    allow_empty: bool = False,
    max_abs: float | None = None,
) -> np.ndarray:
    """Return ``value`` as a float64 array of shape (n, dim).

    A 1-D input of length ``dim`` is read as one row when ``dim`` > 1, and a 1-D
    input is read as n rows of one column when ``dim`` == 1. With ``max_abs``,
    entries must also satisfy ``|value| <= max_abs``.
    """
    arr = _to_numpy(value, name)
    if arr.ndim == 1:
        if dim == 1:
            arr = arr[:, None]
        elif dim is not None and arr.shape[0] == dim:
            arr = arr[None, :]
    if arr.ndim != 2:
        want = f"(N, {dim})" if dim is not None else "(N, d)"
        raise ShapeError(f"{name}: expected shape {want}, got {tuple(arr.shape)}")
    if dim is not None and arr.shape[1] != dim:
        raise ShapeError(f"{name}: expected shape (N, {dim}), got {tuple(arr.shape)}")
    if arr.shape[0] == 0 and not allow_empty:
        raise ValueRangeError(f"{name}: expected at least one row, got an empty array")
    _check_finite(arr, name)
    check_max_abs(arr, name, max_abs)
    return arr


def as_vector(
    value: Any,
    name: str,
    length: int | None = None,
    allow_empty: bool = False,
    max_abs: float | None = None,
) -> np.ndarray:
    """Return ``value`` as a finite float64 vector, of ``length`` entries if given.

    With ``max_abs``, entries must also satisfy ``|value| <= max_abs``.
    """
    arr = _to_numpy(value, name)
    if arr.ndim == 0:
        arr = arr[None]
    if arr.ndim != 1:
        raise ShapeError(f"{name}: expected a vector, got shape {tuple(arr.shape)}")
    if length is not None and arr.shape[0] != length:
        raise ShapeError(f"{name}: expected {length} entries, got {arr.shape[0]}")
    if arr.shape[0] == 0 and not allow_empty:
        raise ValueRangeError(f"{name}: expected at least one entry, got an empty array")
    _check_finite(arr, name)
    check_max_abs(arr, name, max_abs)
    return arr


def refuse_non_real(value: Any, name: str) -> None:
    """Refuse scalars that ``float()`` would read but that are not real numbers.

    Strings (``"0.5"`` would parse), bools (``True`` would be 1.0) and complex numbers
    (the imaginary part would be dropped), as Python, NumPy or torch values, and NumPy
    arrays of any other kind than int/float, are refused naming ``name``; real NumPy
    scalars, real 0-d arrays and real tensors are left to ``float()``.
    """
    if isinstance(value, str | bytes):
        raise ValueRangeError(f"{name}: expected a number, got {value!r}")
    if isinstance(value, bool | np.bool_):
        raise ValueRangeError(f"{name}: expected a number, got a bool {value!r}")
    if isinstance(value, complex | np.complexfloating):
        raise ValueRangeError(f"{name}: expected a real number, got a complex {value!r}")
    if isinstance(value, np.generic) and not isinstance(value, np.integer | np.floating):
        raise ValueRangeError(f"{name}: expected a number, got a {type(value).__name__}")
    if isinstance(value, np.ndarray) and value.dtype.kind not in "iuf":
        raise ValueRangeError(f"{name}: expected a number, got an array of dtype {value.dtype}")
    if isinstance(value, torch.Tensor) and (value.is_complex() or value.dtype == torch.bool):
        raise ValueRangeError(f"{name}: expected a number, got a {value.dtype} tensor")


def check_finite_scalar(value: Any, name: str) -> float:
    """Return ``value`` as a finite float.

    Strings, bools and complex numbers (Python, NumPy or torch) are refused with a
    ValueRangeError naming ``name``, not read as numbers; real NumPy scalars, real
    0-d arrays and real 0-d tensors are accepted.
    """
    refuse_non_real(value, name)
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueRangeError(f"{name}: expected a number, got {value!r}") from exc
    if not math.isfinite(out):
        raise ValueRangeError(f"{name}: expected a finite number, got {out}")
    return out


def check_positive(value: Any, name: str, strict: bool = True) -> float:
    """Return ``value`` as a finite float > 0 (``>= 0`` when ``strict`` is False)."""
    out = check_finite_scalar(value, name)
    if out < 0 or (strict and out == 0):
        rel = "> 0" if strict else ">= 0"
        raise ValueRangeError(f"{name}: expected a number {rel}, got {out}")
    return out


def check_probability(value: Any, name: str, open_interval: bool = True) -> float:
    """Return ``value`` as a float in (0, 1) (or [0, 1] when not ``open_interval``)."""
    out = check_finite_scalar(value, name)
    ok = 0 < out < 1 if open_interval else 0 <= out <= 1
    if not ok:
        rng = "(0, 1)" if open_interval else "[0, 1]"
        raise ValueRangeError(f"{name}: expected a number in {rng}, got {out}")
    return out


def is_int(value: Any) -> bool:
    """Whether ``value`` is an int (NumPy's included), not a bool."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def check_int(
    value: Any,
    name: str,
    minimum: int | None = 1,
    maximum: int | None = None,
    *,
    optional: bool = False,
    error: type[Exception] = ConfigurationError,
) -> Any:
    """``value`` as a Python int in ``[minimum, maximum]`` (a bound None: open).

    NumPy integers pass; bools, floats (``1.0`` too) and strings are refused with
    ``error`` naming ``name``, as is None unless ``optional`` (then None is returned).
    """
    if optional and value is None:
        return None
    if not (
        is_int(value)
        and (minimum is None or value >= minimum)
        and (maximum is None or value <= maximum)
    ):
        if minimum is not None and maximum is not None:
            want = f"an int in [{minimum}, {maximum}]"
        elif minimum is not None:
            want = f"an int >= {minimum}"
        elif maximum is not None:
            want = f"an int <= {maximum}"
        else:
            want = "an int"
        if optional:
            want = f"{want} or None"
        raise error(f"{name}: expected {want}, got {value!r}")
    return int(value)


def check_flag(value: Any, name: str) -> bool:
    """``value`` as a bool: True/False (or a NumPy bool); anything else (``"no"``,
    ``0``, None) is refused naming ``name``, not read by its truth value."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    raise ConfigurationError(f"{name}: expected True or False, got {value!r}")


def check_name(value: Any, name: str = "name") -> str | None:
    """``value`` as a rater label: a non-empty string, or None (then the owner's default).

    Anything else (``5``, ``["a"]``, ``""``) is refused with a ConfigurationError naming
    ``name``: a label that is not a string would be dropped silently by
    :func:`~arl_wrappers.oracle.rater_name` (which falls back to the class name).
    """
    if value is not None and (not isinstance(value, str) or not value):
        raise ConfigurationError(f"{name}: expected a non-empty string or None, got {value!r}")
    return value


#: the rating text a person may type (the web page, the console): a plain ASCII
#: decimal, e.g. ``"7"``, ``"-0.5"``, ``"7."``, ``".5"``; not ``float()``'s other forms
#: (``"5_0"``, ``"1e3"``, ``"inf"``, ``"0x5"``, non-ASCII digits)
DECIMAL_TEXT = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)")


def parse_decimal(text: str) -> float | None:
    """``text`` (surrounding whitespace ignored) as a float when it is a plain ASCII
    decimal (:data:`DECIMAL_TEXT`), else None. The result is finite unless the digits
    overflow the float range (``float("1" * 400)`` is inf): callers check finiteness."""
    stripped = text.strip()
    if DECIMAL_TEXT.fullmatch(stripped) is None:
        return None
    return float(stripped)


#: the default ``max_pairs`` of ActiveRewardLearner (candidate pairs per query)
DEFAULT_MAX_PAIRS = 2000


def check_effort(effort: Any, query: str) -> dict[str, float]:
    """``effort`` as ``{"rating": c_r, "comparison": c_c}``, both finite and > 0.

    None gives 1.0 each. Only ``query="mixed"`` weighs one kind against the other, so
    with another ``query`` a given ``effort`` would be unused and is refused.
    """
    out = {"rating": 1.0, "comparison": 1.0}
    if effort is None:
        return out
    if query != "mixed":
        raise ConfigurationError(
            f"effort: applies to query='mixed' only (it weighs ratings against "
            f"comparisons), got query={query!r}"
        )
    if not isinstance(effort, Mapping) or not set(effort) <= set(out):
        raise ConfigurationError(
            f"effort: expected a mapping with keys 'rating' and/or 'comparison', got {effort!r}"
        )
    for key, value in effort.items():
        v = check_finite_scalar(value, f"effort[{key!r}]")
        if v <= 0:
            raise ConfigurationError(f"effort[{key!r}]: expected a number > 0, got {v}")
        out[key] = v
    return out


def check_max_pairs(max_pairs: Any, query: str) -> int:
    """``max_pairs`` as an int >= 1; with ``query="rating"`` (no pairs are scored)
    only the default :data:`DEFAULT_MAX_PAIRS` is accepted."""
    max_pairs = check_int(max_pairs, "max_pairs")
    if query == "rating" and max_pairs != DEFAULT_MAX_PAIRS:
        raise ConfigurationError(
            f"max_pairs: applies to query='comparison' or 'mixed' only, got query={query!r}"
        )
    return max_pairs


def check_range(rating_range: Sequence[float] | None, name: str) -> tuple[float, float] | None:
    """Validate an optional (low, high) pair with low < high."""
    if rating_range is None:
        return None
    try:
        low, high = (check_finite_scalar(v, name) for v in rating_range)
    except (TypeError, ValueError) as exc:
        raise ValueRangeError(f"{name}: expected a pair (low, high), got {rating_range!r}") from exc
    if not low < high:
        raise ValueRangeError(f"{name}: expected low < high, got ({low}, {high})")
    return low, high


#: the answers a comparison may carry: b preferred, equal, a preferred
LABELS = (0.0, 0.5, 1.0)


def check_labels(value: Any, name: str = "labels", length: int | None = None) -> np.ndarray:
    """Comparison labels as a float64 vector with entries in {0.0, 0.5, 1.0}.

    1.0: the first episode (a) is preferred, 0.0: the second (b), 0.5: equal. Numbers
    only: bools, strings and None (a skipped comparison is not a label) are refused,
    as are other values, naming ``name``.
    """
    if isinstance(value, bool | np.bool_) or (
        isinstance(value, np.ndarray | torch.Tensor)
        and (
            value.dtype == torch.bool
            if isinstance(value, torch.Tensor)
            else value.dtype.kind == "b"
        )
    ):
        raise ValueRangeError(f"{name}: expected labels 0.0, 0.5 or 1.0, got booleans")
    if isinstance(value, list | tuple) and any(isinstance(v, bool | np.bool_) for v in value):
        raise ValueRangeError(f"{name}: expected labels 0.0, 0.5 or 1.0, got a boolean entry")
    arr = as_vector(value, name, length=length)
    bad = ~np.isin(arr, LABELS)
    if bad.any():
        raise ValueRangeError(
            f"{name}: expected labels 0.0 (b preferred), 0.5 (equal) or 1.0 (a preferred), "
            f"got {float(arr[bad][0])!r}"
        )
    return arr
