"""Checks at the public boundary; each raises an ARLError that names the argument."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from arl_wrappers.errors import ShapeError, ValueRangeError

__all__ = [
    "as_matrix",
    "as_vector",
    "check_finite_scalar",
    "check_positive",
    "check_probability",
]


def _to_numpy(value: Any, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueRangeError(f"{name}: expected numbers, got {type(value).__name__}") from exc
    return arr


def _check_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ValueRangeError(f"{name}: expected finite values, got {bad} NaN/inf entries")


def as_matrix(
    value: Any,
    name: str,
    dim: int | None = None,
    allow_empty: bool = False,
) -> np.ndarray:
    """Return ``value`` as a float64 array of shape (n, dim).

    A 1-D input of length ``dim`` is read as one row when ``dim`` > 1, and a 1-D
    input is read as n rows of one column when ``dim`` == 1.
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
    return arr


def as_vector(
    value: Any,
    name: str,
    length: int | None = None,
    allow_empty: bool = False,
) -> np.ndarray:
    """Return ``value`` as a finite float64 vector, of ``length`` entries if given."""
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
    return arr


def check_finite_scalar(value: Any, name: str) -> float:
    """Return ``value`` as a finite float."""
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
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
