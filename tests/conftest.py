"""Fixtures shared by several test modules."""

from __future__ import annotations

import gc
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator

import pytest
import torch

#: One temporary folder for what libraries write to /tmp by default, removed at the end:
#: SB3's ``learn()`` makes a new folder ``SB3-<time>`` for its logger whenever none was
#: configured (hundreds per test run), and a local Ray keeps every session under
#: ``/tmp/ray``. The tests, and the example scripts they start, use this one instead.
_TEST_TMP: str | None = None


def pytest_configure(config: pytest.Config) -> None:
    global _TEST_TMP
    _TEST_TMP = tempfile.mkdtemp(prefix="arl-tests-")  # short: Ray's socket paths fit
    os.environ.setdefault("SB3_LOGDIR", os.path.join(_TEST_TMP, "sb3"))
    os.environ.setdefault("RAY_TMPDIR", _TEST_TMP)


def pytest_unconfigure(config: pytest.Config) -> None:
    if _TEST_TMP is not None:
        for key in ("SB3_LOGDIR", "RAY_TMPDIR"):
            if os.environ.get(key, "").startswith(_TEST_TMP):
                del os.environ[key]
        shutil.rmtree(_TEST_TMP, ignore_errors=True)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Free what the tests left for interpreter teardown while every module still lives.

    A test that renders a MuJoCo env first imports PyOpenGL inside ``render()``; PyOpenGL
    keeps that stack (and the env) alive (``release_gl_import_frames``), and a GL context
    collected only at teardown prints ``Exception ignored in ... 'NoneType' object has
    no attribute 'OSMesaDestroyContext'``. Release those frames, then collect cycles.
    """
    if "OpenGL._dispatch" in sys.modules:
        from arl_wrappers.ui.replay import release_gl_import_frames

        release_gl_import_frames()
    gc.collect()


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """Run a module's tiny linear algebra single-threaded (``pytestmark =
    pytest.mark.usefixtures("one_thread")``).

    On a loaded 2-core machine, multi-threaded OpenBLAS/torch kernels on 2x2..10x10
    problems spin-wait for each other: a 2 x 1024 triangular solve measured 21 ms with
    2 threads and 22 us with 1.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        yield
    else:
        with threadpool_limits(1):
            yield
    torch.set_num_threads(threads)


# Property tests draw new examples on every run; CI runs one fixed, reproducible set
# (`derandomize`), so a red CI always reproduces with the same command.
try:
    from hypothesis import settings as _hypothesis_settings
except ImportError:  # pragma: no cover - hypothesis is in the test extra
    pass
else:
    import os as _os

    _hypothesis_settings.register_profile("ci", derandomize=True, print_blob=True)
    if _os.environ.get("CI"):
        _hypothesis_settings.load_profile("ci")


@pytest.fixture
def two_threads() -> Iterator[None]:
    """Two torch threads for the test (shared blocks need more than one), restored after."""
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(old)
