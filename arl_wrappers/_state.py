"""Running state of acquisitions and oracles (``resume_state`` / ``load_resume_state``).

Generators' states as numeric arrays (what a store's progress record holds), read
without drawing, and the key checks and nesting the ``load_resume_state`` methods share.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from arl_wrappers.errors import ARLError, ValueRangeError

__all__ = [
    "check_state_keys",
    "load_all_or_nothing",
    "load_nested",
    "load_numpy_rng",
    "load_torch_generator",
    "nested_state",
    "numpy_rng_state",
    "sub_state",
    "torch_generator_state",
]


def numpy_rng_state(rng: np.random.Generator) -> np.ndarray:
    """``rng``'s bit-generator state as a ``(n,)`` uint8 array (its JSON text), read
    without drawing (see :func:`load_numpy_rng`)."""

    def plain(value: Any) -> Any:
        if isinstance(value, np.ndarray):
            return value.tolist()
        if isinstance(value, np.integer):
            return int(value)
        raise TypeError(f"unexpected {type(value).__name__} in a generator state")

    text = json.dumps(rng.bit_generator.state, default=plain, sort_keys=True)
    return np.frombuffer(text.encode("utf-8"), dtype=np.uint8).copy()


def load_numpy_rng(rng: np.random.Generator, value: Any, name: str) -> None:
    """Set ``rng`` to a :func:`numpy_rng_state` of a generator of its kind.

    Raises:
        ValueRangeError: (naming ``name``) not such a state (another bit generator,
            not JSON, fields that do not fit); ``rng`` is as it was.
    """
    current = rng.bit_generator.state
    try:
        arr = np.asarray(value)
        if arr.dtype != np.uint8 or arr.ndim != 1:
            raise ValueError(f"expected a (n,) uint8 array, got {arr.dtype} {arr.shape}")
        state = json.loads(arr.tobytes().decode("utf-8"))
        if not isinstance(state, dict) or state.get("bit_generator") != current["bit_generator"]:
            kind = state.get("bit_generator") if isinstance(state, dict) else None
            raise ValueError(f"a state of {kind!r}, not of {current['bit_generator']!r}")
        rng.bit_generator.state = _like(state, current)
    except (ValueError, TypeError, KeyError, OverflowError, UnicodeDecodeError) as exc:
        rng.bit_generator.state = current
        raise ValueRangeError(f"{name}: not a state of this generator ({exc})") from None


def _like(value: Any, template: Any) -> Any:
    """``value`` (parsed JSON) with lists made arrays where ``template`` has arrays."""
    if isinstance(template, dict):
        if not isinstance(value, dict) or value.keys() != template.keys():
            raise ValueError(f"expected the fields {sorted(template)}")
        return {key: _like(value[key], template[key]) for key in template}
    if isinstance(template, np.ndarray):
        # as objects: a uint64 word >= 2**63 (Philox, SFC64) would become a float64
        items = np.asarray(value, dtype=object)
        info = np.iinfo(template.dtype)
        ints = all(
            isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)
            for v in items.flat
        )
        if items.shape != template.shape or not ints:
            raise ValueError(f"expected {template.shape} integers")
        if not all(info.min <= int(v) <= info.max for v in items.flat):
            raise ValueError(f"expected {template.shape} integers of {template.dtype}")
        return np.array(items.tolist(), dtype=template.dtype).reshape(template.shape)
    return value


def torch_generator_state(gen: torch.Generator) -> np.ndarray:
    """``gen.get_state()`` (read without drawing) as a ``(n,)`` uint8 array."""
    return gen.get_state().numpy().copy()


def load_torch_generator(gen: torch.Generator, value: Any, name: str) -> None:
    """Set ``gen`` to a :func:`torch_generator_state` of a generator of its kind.

    Raises:
        ValueRangeError: (naming ``name``) not a ``(n,)`` uint8 array of this
            generator's state length; ``gen`` is as it was.
    """
    current = gen.get_state()
    arr = np.asarray(value)
    if arr.dtype != np.uint8 or arr.shape != tuple(current.shape):
        raise ValueRangeError(
            f"{name}: expected a {tuple(current.shape)} uint8 generator state, got "
            f"{arr.dtype} {arr.shape}"
        )
    try:
        gen.set_state(torch.from_numpy(arr.copy()))
    except RuntimeError as exc:
        gen.set_state(current)
        raise ValueRangeError(f"{name}: not a state of this generator ({exc})") from None


def check_state_keys(state: Any, expected: Any, name: str = "state") -> None:
    """Refuse a ``state`` mapping whose keys are not ``expected``'s.

    Raises:
        ValueRangeError: (naming ``name``) not a mapping, or other keys.
    """
    if not isinstance(state, Mapping):
        raise ValueRangeError(f"{name}: expected a mapping, got {type(state).__name__}")
    want = sorted(expected)
    if sorted(state) != want:
        raise ValueRangeError(f"{name}: expected the keys {want}, got {sorted(state)}")


def nested_state(part: Any, prefix: str) -> dict[str, np.ndarray]:
    """``part.resume_state()`` under ``prefix/`` (nothing where it has no ``resume_state``)."""
    get = getattr(part, "resume_state", None)
    if not callable(get):
        return {}
    return {f"{prefix}/{key}": np.asarray(value) for key, value in get().items()}


def sub_state(state: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    """The entries of ``state`` under ``prefix/``, with the prefix taken off."""
    head = prefix + "/"
    return {key[len(head) :]: value for key, value in state.items() if key.startswith(head)}


def load_nested(part: Any, state: Mapping[str, Any], prefix: str, name: str) -> None:
    """``part.load_resume_state`` with the entries of ``state`` under ``prefix/`` (a part
    without ``load_resume_state`` takes none)."""
    sub = sub_state(state, prefix)
    load = getattr(part, "load_resume_state", None)
    if callable(load):
        load(sub)
    elif sub:
        raise ValueRangeError(f"{name}: {prefix} keeps no state, got the keys {sorted(sub)}")


def load_all_or_nothing(part: Any, state: Mapping[str, Any]) -> None:
    """``part._load_resume_state(state)`` after a key check against ``part.resume_state()``; a part
    with members (GP-Hedge, a rater panel) is put back as it was when one of them
    refuses its share (the error is raised again)."""
    check_state_keys(state, part.resume_state())
    before = part.resume_state()
    try:
        part._load_resume_state(state)
    except ARLError:
        part._load_resume_state(before)
        raise
