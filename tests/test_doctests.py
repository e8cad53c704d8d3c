"""Every ``>>>`` example in the package's docstrings runs and prints what it shows."""

from __future__ import annotations

import doctest
import importlib
from pathlib import Path

import pytest

import arl_wrappers

_ROOT = Path(arl_wrappers.__file__).parent


def _modules_with_examples() -> dict[str, int]:
    """Module name → its ``>>>`` lines not marked ``+SKIP``."""
    names = {}
    for path in sorted(_ROOT.rglob("*.py")):
        lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ">>>" in ln]
        if lines:
            parts = path.relative_to(_ROOT.parent).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            names[name] = sum("+SKIP" not in ln for ln in lines)
    return names


MODULES = _modules_with_examples()


def test_the_examples_are_found():
    assert {"arl_wrappers.reward_model", "arl_wrappers.experiments", "arl_wrappers.sb3"} <= set(
        MODULES
    )


@pytest.mark.parametrize("name", sorted(MODULES))
def test_docstring_examples(name: str) -> None:
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0
    assert (result.attempted > 0) == (MODULES[name] > 0)  # only +SKIP examples: none run
