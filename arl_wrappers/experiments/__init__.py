"""``arl reproduce``: a generic experiment runner and the paper's experiments.

Layer 5 (an adapter): it wires the bundled tasks (``arl_envs``), the REPS / HiREPS
agents, the learner, and the figures together. See :mod:`.runner` for the file layout
of the results and :mod:`.paper` for the experiments.

Example:
    >>> from arl_wrappers.experiments import EXPERIMENTS, run_experiment
    >>> "fig10_epd_vs_pi" in EXPERIMENTS
    True
    >>> # run_experiment(EXPERIMENTS["fig10_epd_vs_pi"], seeds=3, out="results")
"""

from __future__ import annotations

from arl_wrappers.experiments.paper import EXPERIMENTS, get_experiment
from arl_wrappers.experiments.runner import (
    RECORD_KEYS,
    TASKS,
    Experiment,
    Method,
    RunResult,
    read_records,
    run_experiment,
)

__all__ = [
    "EXPERIMENTS",
    "RECORD_KEYS",
    "TASKS",
    "Experiment",
    "Method",
    "RunResult",
    "get_experiment",
    "read_records",
    "run_experiment",
]
