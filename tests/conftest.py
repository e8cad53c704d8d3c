"""Fixtures shared by several test modules."""

from __future__ import annotations

import gc
import sys
from collections.abc import Iterator

import pytest
import torch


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
