"""A small CleanRL-style argument parser: a dataclass of arguments, one flag per field."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")


def parse_args(cls: type[T], argv: list[str] | None = None) -> T:
    """Build ``cls`` (a dataclass) from ``--field value`` flags; help is the field docs."""
    parser = argparse.ArgumentParser(description=cls.__doc__)
    for field in dataclasses.fields(cls):  # type: ignore[arg-type]
        default: Any = field.default
        if default is dataclasses.MISSING and field.default_factory is not dataclasses.MISSING:
            default = field.default_factory()
        help_text = field.metadata.get("help", "")
        flag = "--" + field.name.replace("_", "-")
        if isinstance(default, bool):
            parser.add_argument(
                flag,
                type=lambda s: s.lower() in ("1", "true", "yes"),
                default=default,
                help=help_text,
            )
        elif isinstance(default, list | tuple):
            elem = type(default[0]) if default else str
            parser.add_argument(flag, type=elem, nargs="+", default=list(default), help=help_text)
        else:
            parser.add_argument(flag, type=type(default), default=default, help=help_text)
    ns = parser.parse_args(argv)
    return cls(**vars(ns))
