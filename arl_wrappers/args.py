"""The examples' and scripts' argument parser: a dataclass of arguments, one flag per field.

Each field's help text is its attribute docstring (the string literal right below the
field) or, failing that, ``field(metadata={"help": ...})``. Used by ``examples/``,
``benchmarks/`` and ``scripts/``.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
from typing import Any, TypeVar

T = TypeVar("T")


def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass: ``{field name: the string below it}``."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = nxt.value.value.strip()
    return docs


def _bool(text: str) -> bool:
    return text.lower() in ("1", "true", "yes", "on")


def parse_args(cls: type[T], argv: list[str] | None = None) -> T:
    """Build ``cls`` (a dataclass) from ``--field-name value`` flags."""
    parser = argparse.ArgumentParser(description=(cls.__doc__ or "").strip().splitlines()[0])
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        default: Any = f.default
        if default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        text = docs.get(f.name) or f.metadata.get("help", "")
        help_text = f"{text} (default: {default})"
        flag = "--" + f.name.replace("_", "-")
        if isinstance(default, bool):
            parser.add_argument(flag, type=_bool, default=default, help=help_text)
        elif isinstance(default, list | tuple):
            elem = type(default[0]) if default else str
            parser.add_argument(flag, type=elem, nargs="+", default=list(default), help=help_text)
        else:
            parser.add_argument(flag, type=type(default), default=default, help=help_text)
    return cls(**vars(parser.parse_args(argv)))
