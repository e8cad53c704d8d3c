"""Test helpers for the ``arl`` command line: run it in-process, hash a results folder."""

from __future__ import annotations

import contextlib
import hashlib
import io
from pathlib import Path

from arl_wrappers.cli import main


def call_cli(argv: list[str]) -> tuple[int, str, str]:
    """``main(argv)`` as the console script runs it: ``(exit status, stdout, stderr)``.

    argparse's usage errors (``SystemExit``) give their status; any other exception
    (a traceback for the user) propagates and fails the test.
    """
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return code, out.getvalue(), err.getvalue()


def snapshot(folder: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of every file under ``folder``."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }
