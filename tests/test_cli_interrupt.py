"""``arl reproduce`` stopped by Ctrl-C or a library error: the CLI prints the error's
notes (the runner's note naming the folder that keeps the finished runs, the run that
failed) after ``arl: interrupted`` / ``arl: error: ...``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

import arl_wrappers.experiments as experiments
from arl_wrappers import cli
from arl_wrappers.errors import ConfigurationError

KEPT = "the 2 runs that finished are kept in '/x/.fig6_sparse.tmp-ab/fig6_sparse/runs'"


def _reproduce(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, exc: BaseException) -> int:
    """``arl reproduce fig6_sparse --quick`` with a runner that raises ``exc``; the
    exit status."""

    def runner(*args: Any, **kwargs: Any) -> dict[str, Any]:
        raise exc

    monkeypatch.setattr(experiments, "run_experiment", runner)
    argv = ["reproduce", "fig6_sparse", "--quick", "--no-progress", "--out", str(tmp_path)]
    return cli.main(argv)


def test_ctrl_c_prints_the_note_naming_the_kept_runs(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    exc = KeyboardInterrupt()
    exc.add_note(KEPT)
    code = _reproduce(monkeypatch, tmp_path, exc)
    err = capsys.readouterr().err
    assert code == 130
    assert err.splitlines() == ["arl: interrupted", f"arl: note: {KEPT}"]


def test_an_error_prints_its_notes_in_order(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    exc = ConfigurationError("method: it failed")
    exc.add_note("in run 'BO' seed 3")
    exc.add_note(KEPT)
    code = _reproduce(monkeypatch, tmp_path, exc)
    err = capsys.readouterr().err
    assert code == 2
    assert err.splitlines() == [
        "arl: error: method: it failed",
        "arl: note: in run 'BO' seed 3",
        f"arl: note: {KEPT}",
    ]


def test_without_notes_the_message_is_unchanged(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = _reproduce(monkeypatch, tmp_path, KeyboardInterrupt())
    assert code == 130
    assert capsys.readouterr().err == "arl: interrupted\n"
