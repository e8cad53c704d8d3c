"""A tiny logger with the Stable-Baselines3 ``Logger`` interface, for the episodic agents.

The REPS/HiREPS agents log through an object with SB3's ``record(key, value,
exclude=None)`` / ``dump(step)`` interface. :func:`make_logger` returns SB3's own
``stable_baselines3.common.logger.Logger`` when SB3 is installed (imported lazily: SB3
is an optional extra), otherwise the :class:`Logger` below, which writes the same
key/value tables to stdout and rows to a CSV file.

Example:
    >>> log = Logger(output_formats=[])
    >>> log.record("train/kl", 0.5)
    >>> log.name_to_value["train/kl"]
    0.5
    >>> log.dump(step=10)
"""

from __future__ import annotations

import csv
import os
import sys
from collections import defaultdict
from collections.abc import Sequence
from typing import Any, TextIO

from arl_wrappers.errors import ConfigurationError

__all__ = ["CSVOutputFormat", "HumanOutputFormat", "Logger", "make_logger"]

_FORMATS = ("stdout", "csv")


class HumanOutputFormat:
    """Writes each dump as an aligned key/value table to a text stream (SB3's layout)."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = sys.stdout if stream is None else stream

    def write(self, key_values: dict[str, Any], step: int = 0) -> None:
        if not key_values:
            return
        rows = [(k, _fmt(v)) for k, v in sorted(key_values.items())]
        kw = max(len(k) for k, _ in rows)
        vw = max(len(v) for _, v in rows)
        line = "-" * (kw + vw + 7)
        out = [line] + [f"| {k:<{kw}} | {v:<{vw}} |" for k, v in rows] + [line]
        self.stream.write("\n".join(out) + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Nothing to release for stdout."""


class CSVOutputFormat:
    """Appends one row per dump to ``path``; new keys extend the header (file rewritten)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self.keys: list[str] = []
        self.rows: list[dict[str, Any]] = []

    def write(self, key_values: dict[str, Any], step: int = 0) -> None:
        if not key_values:
            return
        new = [k for k in key_values if k not in self.keys]
        self.rows.append(dict(key_values))
        if new:
            self.keys.extend(new)
            rows, mode = self.rows, "w"
        else:
            rows, mode = self.rows[-1:], "a"
        with open(self.path, mode, newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=self.keys, restval="")
            if mode == "w":
                writer.writeheader()
            writer.writerows(rows)

    def close(self) -> None:
        """Rows are written at every dump: nothing to flush."""


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:<8.3g}"
    return str(value)


class Logger:
    """Minimal stand-in for ``stable_baselines3.common.logger.Logger``.

    Args:
        folder: where file outputs live (None: no files).
        output_formats: writers with ``write(key_values, step)`` and ``close()``;
            default stdout only.
    """

    def __init__(
        self, folder: str | None = None, output_formats: Sequence[Any] | None = None
    ) -> None:
        self.folder = folder
        self.output_formats = (
            [HumanOutputFormat()] if output_formats is None else list(output_formats)
        )
        self.name_to_value: dict[str, Any] = {}
        self._sums: dict[str, float] = defaultdict(float)
        self._counts: dict[str, int] = defaultdict(int)

    def record(self, key: str, value: Any, exclude: str | tuple[str, ...] | None = None) -> None:
        """Log ``value`` under ``key`` for the next :meth:`dump` (last value wins)."""
        self.name_to_value[key] = value

    def record_mean(
        self, key: str, value: Any, exclude: str | tuple[str, ...] | None = None
    ) -> None:
        """Log the running mean of the values recorded under ``key`` until the next dump."""
        self._sums[key] += float(value)
        self._counts[key] += 1
        self.name_to_value[key] = self._sums[key] / self._counts[key]

    def dump(self, step: int = 0) -> None:
        """Write the recorded values to every output and clear them."""
        for fmt in self.output_formats:
            fmt.write(dict(self.name_to_value), step)
        self.name_to_value.clear()
        self._sums.clear()
        self._counts.clear()

    def get_dir(self) -> str | None:
        """The folder of file outputs (None without one)."""
        return self.folder

    def close(self) -> None:
        """Close every output."""
        for fmt in self.output_formats:
            fmt.close()


def make_logger(
    folder: str | os.PathLike[str] | None = None,
    format_strings: Sequence[str] = ("stdout",),
    *,
    use_sb3: bool | None = None,
) -> Any:
    """A logger writing to ``format_strings`` (``"stdout"``, ``"csv"``).

    Args:
        folder: folder of the CSV output (``progress.csv``); needed for ``"csv"``.
        format_strings: outputs; ``()`` gives a silent logger (values still recorded).
        use_sb3: True: SB3's ``Logger`` (error if SB3 is missing); False: this module's
            :class:`Logger`; None: SB3's when importable.

    Raises:
        ConfigurationError: an unknown format, ``"csv"`` without ``folder``, or
            ``use_sb3=True`` without SB3 installed.
    """
    formats = list(format_strings)
    bad = [f for f in formats if f not in _FORMATS]
    if bad:
        raise ConfigurationError(f"format_strings: expected items of {_FORMATS}, got {bad}")
    path = None if folder is None else os.fspath(folder)
    if "csv" in formats and path is None:
        raise ConfigurationError("folder: the 'csv' output needs a folder")
    if path is not None:
        os.makedirs(path, exist_ok=True)
    sb3 = None
    if use_sb3 is not False:
        try:
            from stable_baselines3.common import logger as sb3
        except ImportError:
            if use_sb3:
                raise ConfigurationError(
                    "use_sb3: stable-baselines3 is not installed (pip install arl-wrappers[sb3])"
                ) from None
    if sb3 is not None:
        outs = [sb3.make_output_format(f, path or ".") for f in formats]
        return sb3.Logger(folder=path, output_formats=outs)
    outs2: list[Any] = []
    for f in formats:
        if f == "stdout":
            outs2.append(HumanOutputFormat())
        else:
            outs2.append(CSVOutputFormat(os.path.join(path or ".", "progress.csv")))
    return Logger(folder=path, output_formats=outs2)
