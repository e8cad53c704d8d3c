"""The examples' and scripts' argument parser: a dataclass of arguments, one flag per field.

Each field's help text is its attribute docstring (the string literal right below the
field) or, failing that, ``field(metadata={"help": ...})``. Used by ``examples/``,
``benchmarks/`` and ``scripts/``.

A flag's type is the field's annotation when that is a plain class (``lr: float = 1``
parses ``--lr 0.5``), ``X`` for ``X | None`` (a field with default None is set from
the command line as an ``X``), else the default's type. Booleans take ``1/true/yes/on``
or ``0/false/no/off`` (any case); other text is an error naming the flag.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing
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


_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


def _bool(text: str) -> bool:
    """An argparse ``type`` for booleans: ``1/true/yes/on`` or ``0/false/no/off``
    (any case, surrounding whitespace ignored); other text raises (argparse then
    reports ``argument --flag: invalid boolean value``)."""
    word = text.strip().lower()
    if word in _TRUE:
        return True
    if word in _FALSE:
        return False
    raise ValueError(f"expected one of {'/'.join(_TRUE + _FALSE)}, got {text!r}")


_bool.__name__ = "boolean"  # argparse names the type in its error message


def _annotations(cls: type) -> dict[str, Any]:
    """The resolved annotations of ``cls``'s fields; empty when they cannot be resolved."""
    try:
        return typing.get_type_hints(cls)
    except Exception:  # an annotation naming what the module cannot resolve
        return {}


def _scalar_type(annotation: Any) -> type | None:
    """The class a flag's text converts to from a field's annotation: the annotation
    itself when it is a plain class (not a container), ``X`` for ``X | None``; None
    when the annotation says nothing usable (generics, unions of several classes)."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _scalar_type(args[0]) if len(args) == 1 else None
    if (
        isinstance(annotation, type)
        and annotation not in (Any, object)
        and not issubclass(annotation, list | tuple | dict | set)
    ):
        return annotation
    return None


def _flag_type(annotation: Any, default: Any) -> Any:
    """What a (non-bool, non-list) flag's text is converted with: the annotation's class
    when the default is None, is an instance of it, or is an int for a ``float`` field;
    else the default's type (a default None with no usable annotation: ``str``)."""
    annotated = _scalar_type(annotation)
    if annotated is not None:
        try:
            fits = isinstance(default, annotated)
        except TypeError:  # e.g. a Protocol that is not runtime-checkable
            fits = False
        if default is None or fits or (annotated is float and isinstance(default, int)):
            return annotated
    return str if default is None else type(default)


def parse_args(cls: type[T], argv: list[str] | None = None) -> T:
    """Build ``cls`` (a dataclass) from ``--field-name value`` flags.

    Invalid text for a flag (``--render ture``, ``--seed x``) exits through argparse
    with an error naming the flag (SystemExit 2), as argparse does.
    """
    parser = argparse.ArgumentParser(description=(cls.__doc__ or "").strip().splitlines()[0])
    docs = field_docs(cls)
    hints = _annotations(cls)
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        default: Any = f.default
        if default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        text = docs.get(f.name) or f.metadata.get("help", "")
        help_text = f"{text} (default: {default})"
        flag = "--" + f.name.replace("_", "-")
        if isinstance(default, bool) or _scalar_type(hints.get(f.name)) is bool:
            parser.add_argument(flag, type=_bool, default=default, help=help_text)
        elif isinstance(default, list | tuple):
            elem = type(default[0]) if default else str
            parser.add_argument(flag, type=elem, nargs="+", default=list(default), help=help_text)
        else:
            kind = _flag_type(hints.get(f.name), default)
            parser.add_argument(flag, type=kind, default=default, help=help_text)
    return cls(**vars(parser.parse_args(argv)))
