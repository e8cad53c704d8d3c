"""An experiment's configuration is checked before anything runs or is written: the
Experiment and Method fields when they are made, what the runs would build (oracle,
acquisitions, learner) when ``run_experiment`` starts."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from arl_wrappers.errors import ConfigurationError, ValueRangeError
from arl_wrappers.experiments import EXPERIMENTS, Experiment, Method, run_experiment
from arl_wrappers.experiments.config import method_slug


def _exp(**kw: Any) -> Experiment:
    base: dict[str, Any] = {"name": "x", "title": "t", "task": "via1", "methods": (Method("m"),)}
    base.update(kw)
    return Experiment(**base)


@pytest.mark.parametrize(
    ("kw", "error", "match"),
    [
        ({"name": "../escape"}, ConfigurationError, "name: expected letters"),
        ({"name": ""}, ConfigurationError, "name:"),
        ({"task": "five_lnk"}, ConfigurationError, "task: expected one of .*'five_link'"),
        ({"methods": ()}, ConfigurationError, "methods: expected a non-empty tuple"),
        ({"methods": [Method("m")]}, ConfigurationError, "methods: expected a non-empty tuple"),
        (
            {"methods": (Method("PI l=1"), Method("PI l-1"))},
            ConfigurationError,
            r"methods: the label 'PI l-1' names the same files as 'PI l=1' \(pi_l_1_seed",
        ),
        ({"methods": (Method("!!!"),)}, ConfigurationError, "methods: the label '!!!' has no"),
        ({"iterations": 0}, ValueRangeError, "iterations: expected an int >= 1, got 0"),
        ({"quick_iterations": -1}, ValueRangeError, "quick_iterations: expected an int >= 1"),
        ({"samples": 1}, ValueRangeError, "samples: expected an int >= 2, got 1"),
        ({"quick_samples": 2.5}, ValueRangeError, "quick_samples: expected an int"),
        ({"seeds": True}, ValueRangeError, "seeds: expected an int >= 1"),
        ({"epsilon": 0.0}, ValueRangeError, "epsilon: expected a number > 0"),
        ({"noise_std": float("nan")}, ValueRangeError, "noise_std"),
        ({"kind": "curvs"}, ConfigurationError, "kind: expected one of"),
        (
            {"methods": (Method("w", options={"warmup_iterations": 3}),), "iterations": 3},
            ValueRangeError,
            r"options\['warmup_iterations'\]: expected fewer than the experiment's 3",
        ),
        (
            {"task": "five_link", "methods": (Method("P", learner="sb3"),)},
            ConfigurationError,
            r"methods: learner 'sb3' needs a task with a step-based env .*'five_link' has none",
        ),
        (
            {"task": "via1_features", "methods": (Method("I", learner="irl", acquisition="none"),)},
            ConfigurationError,
            r"methods: learner 'irl' needs a task with demonstrations .*'via1_features'",
        ),
        (
            {
                "task": "grasp_box",
                "methods": (Method("T", learner="transfer", options={"targets": ("via2",)}),),
            },
            ConfigurationError,
            r"options\['targets'\]: a transfer learns the box's 5-d outcomes.*\['via2'\]",
        ),
    ],
)
def test_experiment_fields_are_checked_when_made(kw: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        _exp(**kw)


@pytest.mark.parametrize(
    ("kw", "error", "match"),
    [
        ({"task": "via_1"}, ConfigurationError, "task: expected None or one of"),
        (
            {"learner": "transfer", "options": {"targets": ("grasp_pestel",)}},
            ConfigurationError,
            r"options\['targets'\]: expected a non-empty sequence",
        ),
        (
            {"learner": "transfer", "options": {"targets": "grasp_pestle"}},
            ConfigurationError,
            r"options\['targets'\]",
        ),
        (
            {"acquisition": "none", "options": {"rater": {"kind": "skip"}}},
            ConfigurationError,
            r"options: acquisition 'none' has no reward model, so \['rater'\]",
        ),
        ({"acquisition": "none", "max_queries": 5}, ConfigurationError, "max_queries:"),
        (
            {"options": {"query": "rating", "pair": {"kind": "random"}}},
            ConfigurationError,
            r"options: \['pair'\] apply to comparison queries only",
        ),
        (
            {"options": {"query": "comparison", "effort": {"comparison": 2.0}}},
            ConfigurationError,
            "options: 'effort' weighs the kinds of a mixed query only",
        ),
        ({"learner": "bo", "acquisition": "ucb"}, ConfigurationError, "acquisition: the 'bo'"),
        ({"learner": "irl"}, ConfigurationError, "acquisition: the 'irl' learner runs 'none'"),
        (
            {"options": {"warmup_samples": 0}},
            ValueRangeError,
            r"options\['warmup_samples'\]: expected an int >= 2, got 0",
        ),
        (
            {"options": {"warmup_iterations": -2}},
            ValueRangeError,
            r"options\['warmup_iterations'\]: expected an int >= 0",
        ),
    ],
)
def test_method_fields_are_checked_when_made(kw: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        Method("m", **kw)


@pytest.mark.parametrize(
    ("method", "match"),
    [
        (Method("m", options={"rater": {"kind": "skip"}}), r"kind 'skip' needs \['skip_below'\]"),
        (
            Method("m", options={"rater": {"kind": "biased", "scale": 0.5, "shift": 1.0}}),
            r"not taken \['shift'\]",
        ),
        (Method("m", options={"rater": "skip"}), r"options\['rater'\]: expected a mapping"),
        (Method("m", options={"rater": {"kind": "angry"}}), "rater: unknown kind 'angry'"),
        (Method("m", acquisition="naive"), "acquisition: 'naive' needs a task with a hand"),
        (Method("m", params={"kapa": 0.1}), r"acquisition: 'epd' takes no \['kapa'\]"),
    ],
)
def test_run_experiment_refuses_what_a_run_would_fail_on_before_any_run(
    method: Method, match: str, tmp_path: Path
) -> None:
    exp = _exp(methods=(Method("good"), method))
    with pytest.raises(ConfigurationError, match=match):
        run_experiment(exp, [0, 1], quick=True, out=tmp_path, workers=2, progress_bar=False)
    assert list(tmp_path.iterdir()) == []  # no folder, no CSV of the good method


def test_the_gp_reward_model_refuses_bool_counts() -> None:
    from arl_wrappers import GPRewardModel

    for kw, name, bound in (
        ({"outcome_dim": True}, "outcome_dim", r"in \[1, 1000000\]"),
        ({"n_restarts": True}, "n_restarts", ">= 1"),
    ):
        with pytest.raises(ConfigurationError, match=f"^{name}: expected an int {bound}, got True"):
            GPRewardModel(**{"outcome_dim": 2, **kw})
    with pytest.raises(ConfigurationError, match="^max_iter: expected an int >= 1, got False"):
        GPRewardModel(2, max_iter=False)


def test_bundled_experiments_pass_their_checks() -> None:
    from arl_wrappers.experiments.training import check_method

    for exp in EXPERIMENTS.values():
        slugs = [method_slug(m.label) for m in exp.methods]
        assert len(set(slugs)) == len(slugs), exp.name
        for m in exp.methods:
            check_method(m, exp)
