"""Checks of a saved reward-model state (what ``GPRewardModel.load`` accepts).

A state read from a file is untrusted: every key, type, shape and range is checked,
each message starting with ``state``, before anything is restored.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from arl_wrappers._validation import MAX_ABS, check_finite_scalar, check_max_abs, is_int
from arl_wrappers.answers import check_answers_state, check_bounds
from arl_wrappers.errors import ShapeError, StoreError, ValueRangeError

__all__ = ["FORMAT_VERSION", "MAX_ABS", "MAX_VARIANCE", "MIN_STD", "is_int", "validate_state"]

#: version of the state format
FORMAT_VERSION = 1
# MAX_ABS (largest |outcome| and |rating| accepted, 1e100) is defined in _validation
# and re-exported here (``__all__``).
#: Largest variance hyper-parameter (outputscale θ0², noise β) in rating units²:
#: ratings within ±MAX_ABS have variances <= 2e200; 1e250 leaves room while
#: β / y_std² (y_std >= 1e-12) and kernel diagonals K + βI stay finite.
MAX_VARIANCE = 1e250
#: The standardisation falls back to y_std = 1 below this rating std (as always).
MIN_STD = 1e-12
#: Bounds of the internal lengthscales (scaled-outcome units) and outputscale
#: (standardised-rating units²) that the kernel's constraints, and so fit and
#: ``_set_internal``, keep (``_ExactGP``, ``_StepGP``): a saved state outside them was
#: not written by ``save`` and would be clamped silently on load.
LENGTHSCALE_BOUNDS = (1e-3, 1e3)
OUTPUTSCALE_BOUNDS = (1e-6, 1e6)


_STATE_KEYS = frozenset(
    {
        "format_version",
        "config",
        "train_x",
        "train_y",
        "stats_count",
        "stats_mean",
        "stats_m2",
        "x_shift",
        "x_scale",
        "y_mean",
        "y_std",
        "fitted",
        "lengthscale",
        "outputscale",
        "noise",
    }
)
_CONFIG_KEYS = frozenset(
    {
        "outcome_dim",
        "standardize",
        "scale_outcomes",
        "noise_floor",
        "n_restarts",
        "max_iter",
        "seed",
        "optimizer",
        "hyperpriors",
    }
)


#: configuration written only when it differs from the default
_OPTIONAL_CONFIG_KEYS = frozenset(
    {
        "rater_model",
        "comparison_noise",
        "tie_comparison_noise",
        "method",
        "n_inducing",
        "max_exact",
        "fit_ratings",
        "ard",
    }
)

_INT_DTYPES = (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)


def _state_array(
    state: Mapping[str, Any],
    key: str,
    shape: tuple[int, ...],
    max_abs: float | None = None,
    low: float | None = None,
    low_strict: bool = False,
) -> torch.Tensor:
    """``state[key]`` as a float64 CPU tensor of ``shape`` with checked values (a copy:
    the model restored from it never holds the caller's tensor)."""
    value = state[key]
    if not isinstance(value, torch.Tensor | np.ndarray):
        raise StoreError(f"state: {key} expected a tensor, got {type(value).__name__}")
    if isinstance(value, np.ndarray) and not value.flags.writeable:
        value = value.copy()  # (torch warns about wrapping read-only memory)
    try:
        t = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise StoreError(f"state: {key} expected a numeric tensor: {exc}") from exc
    if t.is_complex() or not (t.is_floating_point() or t.dtype in _INT_DTYPES):
        raise StoreError(f"state: {key} expected a real-valued tensor, got dtype {t.dtype}")
    if tuple(t.shape) != shape:
        raise ShapeError(f"state: {key} expected shape {shape}, got {tuple(t.shape)}")
    t = t.detach().to(device="cpu", dtype=torch.float64, copy=True)
    if not bool(torch.isfinite(t).all()):
        raise ValueRangeError(f"state: {key} expected finite values, got NaN/inf entries")
    if max_abs is not None:
        check_max_abs(t.numpy(), f"state: {key}", max_abs)
    if low is not None and t.numel() > 0:
        smallest = float(t.min())
        if smallest < low or (low_strict and smallest == low):
            rel = ">" if low_strict else ">="
            raise ValueRangeError(f"state: {key} expected values {rel} {low:g}, got {smallest:g}")
    return t


def _state_number(state: Mapping[str, Any], key: str) -> float:
    """``state[key]`` as a finite float (a real number or a one-element tensor)."""
    value = state[key]
    if isinstance(value, torch.Tensor):
        if value.numel() != 1 or value.is_complex() or value.dtype == torch.bool:
            raise StoreError(f"state: {key} expected a number, got a {value.dtype} tensor")
        value = value.item()
    elif isinstance(value, np.ndarray):
        if value.size != 1 or value.dtype.kind not in "iuf":
            raise StoreError(f"state: {key} expected a number, got a {value.dtype} array")
        value = value.item()
    if isinstance(value, bool | np.bool_) or not isinstance(
        value, int | float | np.integer | np.floating
    ):
        raise StoreError(f"state: {key} expected a number, got {type(value).__name__}")
    return check_finite_scalar(value, f"state: {key}")


def _noise_floor(cfg: Mapping[str, Any]) -> float | None:
    """The config's ``noise_floor`` when it is a finite number > 0 (else None: the
    model's constructor refuses it, naming ``noise_floor``)."""
    floor = cfg.get("noise_floor")
    if isinstance(floor, bool | np.bool_) or not isinstance(floor, int | float | np.floating):
        return None
    floor = float(floor)
    return floor if math.isfinite(floor) and floor > 0 else None


def validate_state(
    state: Any, outcome_dim: int | None, *, episodes: bool = False
) -> dict[str, Any]:
    """Check a :meth:`GPRewardModel.state_dict` completely; return it with clean values.

    ``outcome_dim`` None takes it from ``state["config"]``; ``episodes``: a step
    model's state, whose compared inputs are episodes (see
    :func:`~arl_wrappers.answers.check_answers_state`). Raises StoreError (format,
    keys, types), ShapeError (shapes against ``outcome_dim``) or ValueRangeError
    (NaN/inf, ranges), each message starting with ``state``. Ranges include the
    bounds fit keeps (internal units): lengthscales within :data:`LENGTHSCALE_BOUNDS`,
    the outputscale within :data:`OUTPUTSCALE_BOUNDS`, the noise at or above the
    config's ``noise_floor``, and the raters' parameters (``check_answers_state``);
    a model never holds others, and ``_set_internal`` would clamp them silently.
    """
    if not isinstance(state, Mapping):
        raise StoreError(
            f"state: expected a mapping from GPRewardModel.state_dict(), got {type(state).__name__}"
        )
    version = state.get("format_version")
    if not is_int(version) or version != FORMAT_VERSION:
        raise StoreError(
            f"state: unsupported format_version {version!r}, expected {FORMAT_VERSION}"
        )
    keys = set(state.keys()) - {"answers"}
    if keys != _STATE_KEYS:
        missing = sorted(_STATE_KEYS - keys)
        unknown = sorted(map(str, keys - _STATE_KEYS))
        raise StoreError(f"state: missing keys {missing}, unknown keys {unknown}")
    cfg = state["config"]
    if not isinstance(cfg, Mapping) or not (
        _CONFIG_KEYS <= set(cfg.keys()) <= _CONFIG_KEYS | _OPTIONAL_CONFIG_KEYS
    ):
        got = sorted(map(str, cfg.keys())) if isinstance(cfg, Mapping) else type(cfg).__name__
        raise StoreError(f"state: config expected the keys {sorted(_CONFIG_KEYS)}, got {got}")
    dim = cfg["outcome_dim"]
    if not is_int(dim) or dim < 1:
        raise StoreError(f"state: config outcome_dim expected an int >= 1, got {dim!r}")
    if outcome_dim is not None and int(dim) != outcome_dim:
        raise ShapeError(f"state: outcome_dim {dim} does not match {outcome_dim}")
    d = int(dim)
    x = state["train_x"]
    m = int(x.shape[0]) if isinstance(x, torch.Tensor | np.ndarray) and x.ndim == 2 else -1
    if m < 0:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor | np.ndarray) else None
        raise ShapeError(f"state: train_x expected shape (m, {d}), got {shape}")
    out: dict[str, Any] = {"format_version": FORMAT_VERSION, "config": dict(cfg)}
    out["train_x"] = _state_array(state, "train_x", (m, d), max_abs=MAX_ABS)
    out["train_y"] = _state_array(state, "train_y", (m,), max_abs=MAX_ABS)
    count = state["stats_count"]
    if isinstance(count, torch.Tensor) and count.numel() == 1 and not count.is_floating_point():
        count = int(count.item())
    if not is_int(count) or count < 0:
        raise ValueRangeError(f"state: stats_count expected an int >= 0, got {count!r}")
    out["stats_count"] = int(count)
    out["stats_mean"] = _state_array(state, "stats_mean", (d,), max_abs=MAX_ABS)
    out["stats_m2"] = _state_array(state, "stats_m2", (d,), low=0.0)
    out["x_shift"] = _state_array(state, "x_shift", (d,), max_abs=MAX_ABS)
    out["x_scale"] = _state_array(
        state, "x_scale", (d,), max_abs=2 * MAX_ABS, low=MIN_STD, low_strict=True
    )
    for key, low, high in (("y_mean", None, MAX_ABS), ("y_std", MIN_STD, 2 * MAX_ABS)):
        v = _state_number(state, key)
        if (low is not None and v <= low) or abs(v) > high:
            lo_txt = f"> {low:g} and " if low is not None else ""
            raise ValueRangeError(f"state: {key} expected {lo_txt}|value| <= {high:g}, got {v:g}")
        out[key] = v
    fitted = state["fitted"]
    if not isinstance(fitted, bool | np.bool_):
        raise StoreError(f"state: fitted expected True or False, got {fitted!r}")
    out["fitted"] = bool(fitted)
    out["lengthscale"] = _state_array(state, "lengthscale", (d,), low=0.0, low_strict=True)
    kept = "internal units, the bounds fit keeps"
    check_bounds(out["lengthscale"], "state: lengthscale", *LENGTHSCALE_BOUNDS, kept)
    y_var = out["y_std"] ** 2
    for key in ("outputscale", "noise"):
        v = _state_number(state, key)
        if v <= 0 or v * y_var > MAX_VARIANCE:
            raise ValueRangeError(
                f"state: {key} expected > 0 and <= {MAX_VARIANCE:g} in rating units², got "
                f"{v:g} (internal units, rating std {out['y_std']:g})"
            )
        out[key] = v
    check_bounds(out["outputscale"], "state: outputscale", *OUTPUTSCALE_BOUNDS, kept)
    floor = _noise_floor(cfg)
    check_bounds(out["noise"], "state: noise", floor, None, "internal units, the noise floor")
    m_ratings = int(out["train_y"].shape[0])
    answers = check_answers_state(
        state.get("answers"),
        m_ratings,
        d,
        episodes=episodes,
        noise_floor=floor,
        max_noise=MAX_VARIANCE / y_var,
    )
    if answers is not None:
        out["answers"] = answers
    return out
