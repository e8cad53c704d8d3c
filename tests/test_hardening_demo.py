"""Issue 15, item 12: GL contexts freed before interpreter teardown; a reproducible demo.

(a) An env rendered under OSMesa and never closed used to print ``Exception ignored in
<function Renderer.__del__> ... 'NoneType' object has no attribute 'OSMesa...'`` at
exit: ``mujoco.Renderer.__del__`` ran after ``mujoco.osmesa``'s globals were torn down.
(b) ``arl demo``'s numbers depended on torch's thread count (one thread per core).
"""

from __future__ import annotations

import csv
import ctypes.util
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from arl_wrappers.demo import DemoConfig, run_demo
from arl_wrappers.errors import ARLError, ConfigurationError
from arl_wrappers.store import RatingStore

requires_osmesa = pytest.mark.skipif(
    ctypes.util.find_library("OSMesa") is None,
    reason="libosmesa6 is not installed (apt-get install -y libosmesa6)",
)


def _run(code: str, cwd: Path, **env: str) -> subprocess.CompletedProcess[str]:
    """Run ``code`` in a fresh interpreter (OSMesa selected before mujoco is imported,
    unless ``env`` unsets it with ``MUJOCO_GL=""``), in ``cwd`` (not the repository, so
    that ``PYTHONPATH`` decides which ``arl_wrappers`` is imported)."""
    full = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", **env}
    full = {k: v for k, v in full.items() if v != ""}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env=full,
        timeout=300,
        cwd=cwd,
    )


def _assert_clean_exit(out: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Exception ignored" not in out.stderr, out.stderr[-3000:]
    assert "Traceback" not in out.stderr, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------- (a) GL contexts
@requires_osmesa
def test_unclosed_rendered_envs_exit_without_gl_tracebacks(tmp_path: Path) -> None:
    """Before: 8 ``Exception ignored in <function Renderer.__del__>`` / ``GLContext``
    tracebacks ("'NoneType' object has no attribute 'OSMesaGetCurrentContext'")."""
    res = _assert_clean_exit(
        _run(
            """
            import json
            import numpy as np
            from arl_envs.five_link import FiveLinkReachEnv, FiveLinkReachEpisodicEnv
            from arl_envs.grasping import GraspEnv
            from arl_envs.pendulum import PendulumSwingUpEnv

            KEEP = []  # module globals: alive until interpreter teardown, never closed
            shapes = []
            for make in (FiveLinkReachEnv, FiveLinkReachEpisodicEnv, PendulumSwingUpEnv,
                         GraspEnv):
                env = make(render_mode="rgb_array", width=64, height=48)
                env.reset(seed=0)
                frame = env.render()
                shapes.append([*frame.shape, float(frame.std())])
                KEEP.append(env)
            print(json.dumps({"shapes": shapes}))
            """,
            tmp_path,
        )
    )
    assert [s[:3] for s in res["shapes"]] == [[48, 64, 3]] * 4
    assert all(s[3] > 5.0 for s in res["shapes"])  # real frames, not blank


@requires_osmesa
def test_close_frees_the_context_now_and_is_idempotent(tmp_path: Path) -> None:
    res = _assert_clean_exit(
        _run(
            """
            import gc, json
            import numpy as np
            from arl_envs.five_link import FiveLinkReachEnv

            env = FiveLinkReachEnv(render_mode="rgb_array", width=64, height=48)
            env.reset(seed=0)
            r = env._renderer
            first = env.render()
            inner = r._renderer
            opened = r.is_open
            env.close()
            freed_by_close = inner._gl_context is None and inner._mjr_context is None
            env.close()  # idempotent
            closed = not r.is_open
            again = env.render()  # a new context after close
            reopened = r.is_open and r._renderer is not inner
            # collected without close: the finalizer frees the context at collection
            inner2 = r._renderer
            del env, r
            gc.collect()
            freed_by_gc = inner2._gl_context is None and inner2._mjr_context is None
            print(json.dumps({
                "opened": opened, "freed_by_close": freed_by_close, "closed": closed,
                "same_frame": bool(np.array_equal(first, again)), "reopened": reopened,
                "freed_by_gc": freed_by_gc,
            }))
            """,
            tmp_path,
        )
    )
    assert res == {
        "opened": True,
        "freed_by_close": True,
        "closed": True,
        "same_frame": True,
        "reopened": True,
        "freed_by_gc": True,
    }


@requires_osmesa
def test_replayed_gymnasium_env_does_not_outlive_the_interpreter(tmp_path: Path) -> None:
    """The test run's own tracebacks: mujoco imported before MUJOCO_GL is chosen (as by
    an earlier test module), so gymnasium imports OSMesa / PyOpenGL inside the first
    ``render()``; PyOpenGL's stored ImportError pinned that stack, the (closed) env
    lived to teardown, and printed ``Exception ignored in <function
    OffScreenViewer.__del__> ... 'NoneType' object has no attribute
    'OSMesaDestroyContext'`` (before: 2 tracebacks)."""
    res = _assert_clean_exit(
        _run(
            """
            import json, os
            import mujoco  # noqa: F401  (before MUJOCO_GL is set)
            import numpy as np
            from arl_wrappers.episode import Episode, Replay
            from arl_wrappers.ui.replay import ensure_headless_gl, replay_episode

            ensure_headless_gl()
            ep = Episode(outcome=np.zeros(2), episode_id="e", replay=Replay(
                seed=0, actions=[[0.1]] * 3, env_id="InvertedPendulum-v5"))
            frames = []
            replay_episode(ep, frame_callback=frames.append,
                           make_kwargs={"width": 32, "height": 24}, warn=False)
            print(json.dumps({"frames": len(frames), "shape": list(frames[0].shape),
                              "gl": os.environ["MUJOCO_GL"]}))
            """,
            tmp_path,
            MUJOCO_GL="",
            PYOPENGL_PLATFORM="",
            DISPLAY="",
            WAYLAND_DISPLAY="",
        )
    )
    assert res == {"frames": 4, "shape": [24, 32, 3], "gl": "osmesa"}


@requires_osmesa
def test_release_gl_import_frames_frees_the_pinned_stack(tmp_path: Path) -> None:
    """PyOpenGL's first import inside a function kept that function's locals alive."""
    res = _assert_clean_exit(
        _run(
            """
            import gc, json, weakref
            from arl_wrappers.ui.replay import release_gl_import_frames

            class Big:
                pass

            def first_render():
                big = Big()  # stands for the env being rendered
                import OpenGL.GL  # noqa: F401  (the first import of PyOpenGL)
                return weakref.ref(big)

            ref = first_render()
            gc.collect()
            pinned = ref() is not None
            dropped = release_gl_import_frames()
            gc.collect()
            print(json.dumps({"pinned": pinned, "dropped": dropped,
                              "freed": ref() is None,
                              "again": release_gl_import_frames()}))
            """,
            tmp_path,
        )
    )
    # "pinned" records PyOpenGL's behaviour (4.x without OpenGL_accelerate)
    if res["pinned"]:
        assert res["dropped"] is True
    assert res["freed"] is True and res["again"] is False


# ----------------------------------------------------------------- (b) the demo
_QUICK = {"iterations": 3, "samples": 20}


def _history(folder: Path) -> list[dict[str, str]]:
    with (folder / "history.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


def _ratings(folder: Path) -> list[tuple[float, tuple[float, ...]]]:
    with RatingStore(folder / "ratings.db") as store:
        (run,) = store.runs()
        return [(r.rating, tuple(r.outcome)) for r in store.records(run)]


_DEMO_IN_SUBPROCESS = """
import json, sys, torch
torch.set_num_threads({threads})
from arl_wrappers.demo import DemoConfig, run_demo
s = run_demo(DemoConfig(out=sys.argv[1], seed=0, progress_bar=False, **{quick!r}))
print(json.dumps({{"final": s["final_true_reward"], "ratings": s["ratings"],
                  "threads_after": torch.get_num_threads(),
                  "run_threads": s.get("environment", {{}}).get("torch_threads")}}))
"""


def _demo_subprocess(out: Path, threads: int) -> dict[str, Any]:
    code = _DEMO_IN_SUBPROCESS.format(threads=threads, quick=_QUICK)
    proc = subprocess.run(
        [sys.executable, "-c", code, str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=out.parent,
        env={**os.environ, "OMP_NUM_THREADS": str(threads)},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_demo_numbers_do_not_depend_on_the_thread_count(tmp_path: Path) -> None:
    """torch with 1 and with 2 threads (its default is one per core): the same history,
    bit for bit, and the same ratings. Before the fix the GP predictions (MKL products)
    differed in the last bits between the two, and REPS carried them on (measured here:
    the ``kl`` and ``mean_true_reward`` columns from the third iteration)."""
    one = _demo_subprocess(tmp_path / "t1", 1)
    two = _demo_subprocess(tmp_path / "t2", 2)
    assert len(_history(tmp_path / "t1")) == 3
    assert _history(tmp_path / "t1") == _history(tmp_path / "t2")
    assert _ratings(tmp_path / "t1") == _ratings(tmp_path / "t2")
    assert one["final"] == two["final"] and one["ratings"] == two["ratings"]
    assert one["run_threads"] == two["run_threads"] == 1
    assert two["threads_after"] == 2  # the caller's setting is restored


def test_demo_twice_in_one_process_is_identical_and_restores_threads(tmp_path: Path) -> None:
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        a = run_demo(DemoConfig(out=str(tmp_path / "a"), progress_bar=False, **_QUICK))
        assert torch.get_num_threads() == 2
        b = run_demo(DemoConfig(out=str(tmp_path / "b"), progress_bar=False, **_QUICK))
    finally:
        torch.set_num_threads(before)
    assert _history(tmp_path / "a") == _history(tmp_path / "b")
    assert _ratings(tmp_path / "a") == _ratings(tmp_path / "b")
    assert (a["final_true_reward"], a["ratings"]) == (b["final_true_reward"], b["ratings"])
    assert len(_history(tmp_path / "a")) == 3 and a["episodes"] == 60
    env = a["environment"]
    assert env["torch_threads"] == 1 and a["config"]["threads"] == 1
    assert set(env["versions"]) == {"numpy", "scipy", "torch", "gpytorch", "botorch", "mujoco"}
    assert env["versions"]["torch"] == torch.__version__
    assert all(lib["num_threads"] == 1 for lib in env["blas"])  # measured inside the run
    assert set(env["env"]) == {"OPENBLAS_CORETYPE", "MKL_CBWR"}


def test_two_demos_started_in_one_second_into_one_folder_keep_their_own_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the run id was demo-seed{seed}-{int(time.time())}: both demos wrote into one run,
    # and each summary counted the other's ratings too
    import arl_wrappers.demo as demo

    monkeypatch.setattr(demo.time, "time", lambda: 1_800_000_000.0)
    out = str(tmp_path / "d")
    a = run_demo(DemoConfig(out=out, progress_bar=False, **_QUICK))
    b = run_demo(DemoConfig(out=out, progress_bar=False, **_QUICK))
    with RatingStore(tmp_path / "d" / "ratings.db") as store:
        runs = store.runs()
        counts = [len(store.records(run)) for run in runs]
    assert len(runs) == 2 and all(run.startswith("demo-seed0-1800000000-") for run in runs)
    assert counts == [a["ratings"], b["ratings"]] and a["ratings"] == b["ratings"] > 0


class _Stop(Exception):
    """Raised where the demo would start building its env (validation passed)."""


@settings(max_examples=40, deadline=None)
@given(
    threads=st.one_of(
        st.integers(-3, 6),
        st.integers(1000, 1100),
        st.booleans(),
        st.floats(allow_nan=True),
        st.none(),
        st.text(max_size=3),
        st.just(2**70),
    )
)
def test_threads_is_validated_before_anything_is_written(tmp_path_factory, threads) -> None:
    import arl_envs.five_link as five_link

    out = tmp_path_factory.mktemp("demo") / "out"
    original = five_link.FiveLinkReachEpisodicEnv

    def stop(*args: Any, **kwargs: Any) -> Any:
        raise _Stop

    five_link.FiveLinkReachEpisodicEnv = stop  # type: ignore[assignment, misc]
    try:
        valid = isinstance(threads, int) and not isinstance(threads, bool) and 1 <= threads <= 1024
        before = torch.get_num_threads()
        if valid:
            with pytest.raises(_Stop):
                run_demo(DemoConfig(out=str(out), threads=threads, progress_bar=False))
        else:
            with pytest.raises(ConfigurationError, match=r"^threads: ") as info:
                run_demo(DemoConfig(out=str(out), threads=threads, progress_bar=False))
            assert isinstance(info.value, ARLError)
            assert not out.exists()  # refused before the folder or the store is made
        assert torch.get_num_threads() == before
    finally:
        five_link.FiveLinkReachEpisodicEnv = original  # type: ignore[misc]
