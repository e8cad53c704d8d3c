"""Test helper: a quick stand-in for the experiment runner's ``run_method``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import arl_wrappers.experiments.runner as runner
from arl_wrappers.experiments.config import RunResult, method_slug


def fake_run(shift: float = 0.0, scalar: Callable[[float], Any] = float) -> Any:
    """A ``run_method`` stand-in: three records (true rewards ``scalar(10 i + seed +
    shift)``, e.g. ``np.float32`` as real runs' values can be), writes its CSV like the
    real one."""

    def run(exp: Any, method: Any, seed: int, quick: bool, out: str) -> RunResult:
        recs = [
            {
                "method": method.label,
                "seed": seed,
                "iteration": i,
                "episodes": 4 * (i + 1),
                "true_reward": scalar(10.0 * i + seed + shift),
                "total_queries": i,
            }
            for i in range(3)
        ]
        runner._write_csv(
            Path(out) / exp.name / "runs" / f"{method_slug(method.label)}_seed{seed}.csv", recs
        )
        return RunResult(method.label, seed, recs, 1.0)

    return run
