"""Aggregate the peer-comparison rows into results.csv, RESULTS.md and peers.png.

Run from the repository root (main environment)::

    python -m benchmarks.peers.aggregate
    python -m benchmarks.peers.aggregate --out-dir /tmp/rows --dest /tmp/report

Reads every ``*.json`` row under ``--out-dir`` (default ``benchmarks/peers/out``:
``run_imitation.py`` and ``run_ours.py`` write there), groups them by (task, arm) —
any subset of the arms and any number of seeds — and writes into ``--dest`` (default
``benchmarks/peers``):

- ``results.csv``: per task and arm, the true return (mean and std over seeds of the
  per-seed 20-episode means), the human interactions (mean, min, max over seeds) and
  their unit, env steps, wall time, the fraction of the floor → true-reward gap closed
  and the reference it is measured against, the reward mode our arm gave the agent
  (``uniform`` / ``sparse``: one number per episode; ``dense``: one per step) and the
  arm's label;
- ``RESULTS.md``: the same as a markdown table, the statement that a rating and a
  comparison are different units of human effort, the reward modes, the ≥ 10× goal
  for every arm of ours present and per task (MET / MISSED / not evaluated, with the
  numbers), issue 14's absolute targets of the step arms (MET / MISSED), machine,
  budgets, wall times, caveats and the commands;
- ``peers.png``: true return vs human interactions (log x), one panel per task, the
  references (true-reward PPO, true-reward SAC where run, the untrained policy,
  random actions) as horizontal bands (mean ± std), imitation per budget, and one
  marker per arm of ours at its mean ratings (horizontal bar: the range over seeds).
"""

from __future__ import annotations

import csv
import json
import math
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from arl_wrappers.args import parse_args
from benchmarks.peers.tasks import EVAL_EPISODES, SAC_STEPS, STEP_BUDGETS, TASKS

HERE = Path(__file__).resolve().parent
#: reference arms (no human interactions), drawn as horizontal bands
REFERENCES = ("random", "initial", "true", "sac-true")
#: our arms (a reward learned from ratings), in table order
OURS = ("epd", "pi", "step-user", "step-user-ml", "step-flat", "step-cmp", "sac-step-user")
#: rows of an earlier configuration of an arm, renamed (no run_ours.py arm of that name)
RENAMED = ("step-user-ml",)
#: our arms on SAC (their gap is measured against ``sac-true`` where that was run)
SAC_ARMS = ("sac-step-user",)
#: our outcome-GP arms (one number per episode) and their acquisition's name
OUTCOME_GP = {"epd": "EPD", "pi": "PI"}
#: the arms this report knows, in table order (imitation at any other budget sorts by
#: its budget among imitation's; an unknown arm comes last, labelled by its name)
ARM_ORDER = [
    *REFERENCES,
    "imitation-50",
    "imitation-200",
    "imitation-1000",
    *OURS,
]
LABELS = {
    "random": "random policy (lower reference)",
    "initial": "untrained PPO policy (every PPO arm's start)",
    "true": "PPO on the true reward (upper reference)",
    "sac-true": "SAC 20k steps on the true reward (SAC's upper reference)",
    "imitation-50": "imitation PreferenceComparisons, 50 comparisons",
    "imitation-200": "imitation PreferenceComparisons, 200 comparisons",
    "imitation-1000": "imitation PreferenceComparisons, 1000 comparisons",
    "epd": "ours, outcome GP + EPD ratings",
    "pi": "ours, outcome GP + PI ratings",
    "step-user": "ours, dense step reward (user step features) + EPD ratings",
    "step-user-ml": "ours, dense step reward (user step features) + EPD ratings, ML-II fit "
    "(the run before hyper-priors were set for this task)",
    "step-flat": "ours, dense step reward (default features: obs + action) + EPD ratings",
    "sac-step-user": "ours, SAC 20k steps, dense step reward (user features) + EPD ratings",
    "step-cmp": "ours, dense step reward (user step features) + pair-EPD comparisons",
}
#: how an outcome-GP arm's reward mode reads in its label
MODE_TEXT = {"uniform": "uniform μ(o)/T", "sparse": "sparse μ(o) at the last step"}
#: issue 14's absolute targets of the step arms: (task, arm) → (mean true return at
#: least, ratings per seed at most, env steps per seed at most; 0: no step bound)
TARGETS = {
    ("pendulum", "step-user"): (-250.0, STEP_BUDGETS[("pendulum", "step-user")], 0),
    ("pendulum", "step-flat"): (-300.0, STEP_BUDGETS[("pendulum", "step-flat")], 0),
    ("pendulum", "sac-step-user"): (-250.0, STEP_BUDGETS[("pendulum", "sac-step-user")], SAC_STEPS),
    ("reacher", "step-user"): (-8.5, STEP_BUDGETS[("reacher", "step-user")], 0),
    # issue 17: comparisons, imitation's unit; >= 10x fewer than imitation needs
    ("reacher", "step-cmp"): (-8.5, STEP_BUDGETS[("reacher", "step-cmp")], 0),
}
#: our arm counts for the goal only where it learned: it closes at least this fraction
#: of the gap between the better of the random and the untrained policy and the
#: true-reward reference
MIN_GAP = 0.5


@dataclass
class Args:
    """Aggregate the peer rows (*.json) into results.csv, RESULTS.md and peers.png."""

    out_dir: str = str(HERE / "out")
    """folder of the JSON rows (run_ours.py / run_imitation.py write there)"""
    dest: str = str(HERE)
    """folder to write results.csv, RESULTS.md and peers.png into (created if missing)"""
    total_wall_s: float = 0.0
    """wall time of the whole benchmark (run_all.sh passes it; 0: not stated)"""
    machine: str = ""
    """machine description for the report (empty: platform + CPU count)"""


def label(arm: str, reward_mode: str = "") -> str:
    """The arm's label; an outcome-GP arm's says its reward mode (``uniform``/``sparse``)."""
    if arm in OUTCOME_GP and reward_mode:
        mode = MODE_TEXT.get(reward_mode, reward_mode)
        return f"ours, outcome GP, {mode} + {OUTCOME_GP[arm]} ratings"
    if arm in LABELS:
        return LABELS[arm]
    if _budget(arm) is not None:
        return f"imitation PreferenceComparisons, {_budget(arm)} comparisons"
    return arm


def _budget(arm: str) -> int | None:
    """imitation's comparisons from its arm name (``imitation-200`` → 200), else None."""
    head, _, tail = arm.partition("-")
    return int(tail) if head == "imitation" and tail.isdigit() else None


def arm_key(arm: str) -> tuple[int, int, str]:
    """Table order: references, imitation by budget, ours, then unknown arms by name."""
    if arm in REFERENCES:
        return (0, REFERENCES.index(arm), "")
    if _budget(arm) is not None:
        return (1, int(_budget(arm) or 0), "")
    if arm in OURS:
        return (2, OURS.index(arm), "")
    return (3, 0, arm)


def load_rows(folder: Path) -> list[dict[str, Any]]:
    """All JSON rows under ``folder``."""
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]


def _reward_mode(row: dict[str, Any]) -> str:
    """The row's reward mode; rows written before it was recorded: the task's for epd/pi."""
    if "reward_mode" in row:
        return str(row["reward_mode"] or "")
    if row["arm"] in OUTCOME_GP and row["task"] in TASKS:
        return TASKS[row["task"]].reward
    return ""


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One summary per (task, arm): means and stds over seeds, and the gap closed."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["arm"]), []).append(r)
    out = []
    for task in TASKS:
        arms = sorted({arm for t, arm in groups if t == task}, key=arm_key)
        for arm in arms:
            g = sorted(groups[(task, arm)], key=lambda r: r["seed"])
            ret = np.array([r["true_return"] for r in g])
            inter = np.array([r["interactions"] for r in g], dtype=float)
            modes = sorted({_reward_mode(r) for r in g} - {""})
            mode = "/".join(modes)
            out.append(
                {
                    "task": task,
                    "env": g[0]["env"],
                    "arm": arm,
                    "unit": g[0]["interaction_unit"],
                    "seeds": len(g),
                    "return_mean": float(ret.mean()),
                    "return_std": float(ret.std(ddof=1)) if len(g) > 1 else 0.0,
                    "returns": " ".join(f"{x:.2f}" for x in ret),
                    "interactions_mean": float(inter.mean()),
                    "interactions_min": int(inter.min()),
                    "interactions_max": int(inter.max()),
                    "interactions": " ".join(str(int(x)) for x in inter),
                    "ppo_timesteps": int(np.mean([r["ppo_timesteps"] for r in g])),
                    "env_steps_mean": int(np.mean([r["env_steps"] for r in g])),
                    "wall_s_mean": float(np.mean([r["wall_s"] for r in g])),
                    "gap_closed": float("nan"),
                    "gap_reference": "",
                    "reward_mode": mode,
                    "env_steps_max": int(max(r["env_steps"] for r in g)),
                    "label": label(arm, mode),
                }
            )
    for task in TASKS:
        ref = {r["arm"]: r["return_mean"] for r in out if r["task"] == task}
        floor = _floor(ref)
        for r in out:
            if r["task"] != task:
                continue
            upper = "sac-true" if r["arm"] in SAC_ARMS and "sac-true" in ref else "true"
            r["gap_closed"] = _gap(r["return_mean"], floor, ref.get(upper))
            r["gap_reference"] = upper if upper in ref and floor is not None else ""
    return out


def _floor(ref: dict[str, float]) -> float | None:
    """The lower reference: the better of the random and the untrained policy."""
    vals = [ref[a] for a in ("random", "initial") if a in ref]
    return max(vals) if vals else None


def _gap(value: float, floor: float | None, true: float | None) -> float:
    """Fraction of the floor → true-reward gap that ``value`` closes (NaN if unknown)."""
    if floor is None or true is None or true == floor:
        return float("nan")
    return (value - floor) / (true - floor)


def fmt_gap(r: dict[str, Any]) -> str:
    """Gap-closed cell: a percentage, or n/a where a reference is missing."""
    return "n/a" if math.isnan(r["gap_closed"]) else f"{100 * r['gap_closed']:.0f} %"


def _ref_name(r: dict[str, Any]) -> str:
    return "true-reward SAC" if r["gap_reference"] == "sac-true" else "true-reward PPO"


def _unit(r: dict[str, Any]) -> str:
    """The arm's interaction unit, plural ("ratings" or "comparisons")."""
    return "comparisons" if r.get("unit") == "comparison" else "ratings"


def _goal_line(ours: dict[str, Any], imit: list[dict[str, Any]]) -> tuple[str, bool | None]:
    """One arm's goal line and whether it meets the goal (None: not evaluated)."""
    ratings = max(ours["interactions_mean"], 1e-9)
    head = (
        f"`{ours['arm']}` ({ours['label']}): ours {ours['return_mean']:.1f} ± "
        f"{ours['return_std']:.1f} (n={ours['seeds']}) with {ours['interactions_mean']:.1f} "
        f"{_unit(ours)} (seeds: {ours['interactions']}; {fmt_gap(ours)} of the floor → "
        f"{_ref_name(ours)} gap)"
    )
    if math.isnan(ours["gap_closed"]):
        return (
            f"{head}; the gap is unknown (no rows of the floor — random, untrained — or of "
            "the true-reward reference) — not evaluated",
            None,
        )
    if ours["gap_closed"] < MIN_GAP:
        return (
            f"{head}; our arm closed less than {100 * MIN_GAP:.0f} % of the gap, so the "
            "comparison does not count for the goal — missed",
            False,
        )
    if not imit:
        return f"{head}; no imitation rows for this task — not evaluated", None
    matching = [r for r in imit if r["return_mean"] >= ours["return_mean"]]
    if matching:
        best = min(matching, key=lambda r: r["interactions_mean"])
        ratio = best["interactions_mean"] / ratings
        met = ratio >= 10
        return (
            f"{head}; imitation reaches at least that return first at "
            f"{best['interactions_mean']:.0f} comparisons ({best['return_mean']:.1f} ± "
            f"{best['return_std']:.1f}): ratio {ratio:.1f}× — {'MET' if met else 'missed'}",
            met,
        )
    top = max(imit, key=lambda r: r["return_mean"])
    largest = max(r["interactions_mean"] for r in imit)
    ratio = largest / ratings
    met = ratio >= 10
    return (
        f"{head}; no imitation budget reaches it (best: {top['return_mean']:.1f} ± "
        f"{top['return_std']:.1f} at {top['interactions_mean']:.0f} comparisons), so "
        f"imitation needs > {largest:.0f} comparisons (its largest budget run): ratio > "
        f"{ratio:.1f}× — {'MET' if met else 'missed'}",
        met,
    )


def goal(summary: list[dict[str, Any]]) -> tuple[list[str], dict[str, str]]:
    """The ≥ 10× goal per task: report lines and the per-task verdicts.

    For each of our arms present (``OURS``): it counts only where it learned — closed
    at least ``MIN_GAP`` of the floor → true-reward gap (matching imitation where
    neither learned says nothing); then the fewest imitation comparisons among the
    budgets whose mean true return is at least ours (imitation reached our return "for
    the same true return" only where its mean is ≥ ours); if no imitation budget
    reaches our return, imitation needed more than its largest budget run. The ratio
    is imitation's comparisons over our mean ratings; met when ≥ 10. A task is MET
    where any of our arms meets it, MISSED where at least one was evaluated and none
    meets it, and "not evaluated" where none could be (no imitation rows, no
    references, no arm of ours).
    """
    lines: list[str] = []
    verdicts: dict[str, str] = {}
    for task in TASKS:
        s = {r["arm"]: r for r in summary if r["task"] == task}
        if not s:
            continue
        imit = sorted((r for r in s.values() if _budget(r["arm"]) is not None), key=_imit_key)
        arm_lines, winners, evaluated = [], [], False
        for arm in (a for a in OURS if a in s):
            line, met = _goal_line(s[arm], imit)
            arm_lines.append(f"  - {line}")
            evaluated = evaluated or met is not None
            if met:
                winners.append(f"`{arm}`")
        if winners:
            verdict, why = "MET", f" (by {', '.join(winners)})"
        elif evaluated:
            verdict, why = "MISSED", ""
        else:
            verdict = "not evaluated"
            why = " (no rows of our arms)" if not arm_lines else ""
        verdicts[task] = verdict
        lines.append(f"- **{task}: {verdict}**{why}")
        lines += arm_lines
    return lines, verdicts


def _imit_key(r: dict[str, Any]) -> int:
    return int(_budget(r["arm"]) or 0)


def verdict_line(verdicts: dict[str, str]) -> str:
    """The goal's headline over the tasks."""
    per_task = "; ".join(f"{t}: {v}" for t, v in verdicts.items())
    if any(v == "MET" for v in verdicts.values()):
        return f"**MET** on at least one task ({per_task})"
    if any(v == "MISSED" for v in verdicts.values()):
        return f"**MISSED** on every task evaluated ({per_task})"
    return f"**NOT EVALUATED** ({per_task or 'no rows'})"


def targets(summary: list[dict[str, Any]]) -> list[str]:
    """Issue 14's absolute targets of the step arms, each MET / MISSED (or no rows)."""
    lines = []
    for (task, arm), (min_return, max_ratings, max_steps) in TARGETS.items():
        unit = "comparisons" if arm == "step-cmp" else "ratings"
        want = f"mean true return ≥ {min_return:g} with ≤ {max_ratings} {unit}"
        if max_steps:
            want += f" in ≤ {max_steps:,} env steps"
        r = next((r for r in summary if r["task"] == task and r["arm"] == arm), None)
        if r is None:
            lines.append(f"- {task} / `{arm}`: {want} — no rows")
            continue
        met = (
            r["return_mean"] >= min_return
            and r["interactions_max"] <= max_ratings
            and (not max_steps or r["env_steps_max"] <= max_steps)
        )
        got = (
            f"{r['return_mean']:.1f} ± {r['return_std']:.1f} (n={r['seeds']}), at most "
            f"{r['interactions_max']} {unit}"
        )
        if max_steps:
            got += f" and {r['env_steps_max']:,} env steps"
        lines.append(
            f"- {task} / `{arm}`: {want} — **{'MET' if met else 'MISSED'}**: {got} over seeds"
        )
    return lines


def write_csv(summary: list[dict[str, Any]], path: Path) -> None:
    """The summary rows as CSV."""
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(summary[0]))
        w.writeheader()
        for r in summary:
            w.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items()})


#: plot style of our arms: (colour, marker)
STYLE = {
    "epd": ("tab:blue", "o"),
    "pi": ("tab:purple", "^"),
    "step-user": ("tab:orange", "D"),
    "step-flat": ("tab:brown", "v"),
    "sac-step-user": ("tab:pink", "*"),
    "step-cmp": ("black", "P"),
}
#: plot style of the reference bands: (colour, line style)
BANDS = {
    "true": ("tab:green", "-"),
    "sac-true": ("tab:cyan", "--"),
    "initial": ("tab:olive", "-"),
    "random": ("tab:gray", "-"),
}


def plot(summary: list[dict[str, Any]], path: Path) -> None:
    """True return vs human interactions, log x, one panel per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in TASKS if any(r["task"] == t for r in summary)]
    legend: dict[str, Any] = {}
    n_series = len({(r["label"]) for r in summary if r["arm"] in BANDS or r["arm"] in OURS}) + 1
    ncol = 2 if len(tasks) > 1 else 1
    legend_rows = math.ceil(n_series / ncol)
    height = 4.4 + 0.2 * legend_rows
    fig, axes = plt.subplots(1, len(tasks), figsize=(6.5 * len(tasks), height), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        s = {r["arm"]: r for r in summary if r["task"] == task}
        for arm, (color, ls) in BANDS.items():
            if arm in s:
                m, sd = s[arm]["return_mean"], s[arm]["return_std"]
                ax.axhspan(m - sd, m + sd, color=color, alpha=0.2)
                ax.axhline(m, color=color, lw=1.2, ls=ls, label=s[arm]["label"])
        imit = sorted((r for r in s.values() if _budget(r["arm"]) is not None), key=_imit_key)
        if imit:
            ax.errorbar(
                [r["interactions_mean"] for r in imit],
                [r["return_mean"] for r in imit],
                yerr=[r["return_std"] for r in imit],
                color="tab:red",
                marker="s",
                capsize=3,
                label="imitation PreferenceComparisons (x: comparisons)",
            )
        for r in imit:
            ax.scatter(
                [float(x) for x in r["interactions"].split()],
                [float(x) for x in r["returns"].split()],
                color="tab:red",
                s=10,
                alpha=0.5,
            )
        for arm, (color, marker) in STYLE.items():
            if arm not in s:
                continue
            r = s[arm]
            ax.scatter(
                [max(float(x), 0.8) for x in r["interactions"].split()],
                [float(x) for x in r["returns"].split()],
                color=color,
                marker=marker,
                s=12,
                alpha=0.5,
            )
            x = max(r["interactions_mean"], 0.8)
            lo = x - max(r["interactions_min"], 0.8)
            hi = max(r["interactions_max"], 0.8) - x
            ax.errorbar(
                [x],
                [r["return_mean"]],
                xerr=[[max(lo, 0.0)], [max(hi, 0.0)]],
                yerr=[r["return_std"]],
                color=color,
                marker=marker,
                ms=10 if marker == "*" else 8,
                capsize=3,
                ls="none",
                label=f"{r['label']} (x: {_unit(r)})",
            )
        ax.set_xscale("log")
        ax.set_xlabel(
            "human interactions (units: see the legend, x: ...)\n"
            "ours: mean over seeds, horizontal bar: range over seeds"
        )
        ax.set_ylabel(f"true return (deterministic policy, {EVAL_EPISODES} episodes)")
        ax.set_title(f"{task}: {s[next(iter(s))]['env']} (mean ± std over seeds; dots: seeds)")
        ax.grid(alpha=0.3, which="both")
        for handle, text in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(text, handle)
    fig.legend(
        list(legend.values()),
        list(legend),
        loc="lower center",
        ncol=ncol,
        fontsize=8,
        frameon=False,
    )
    fig.tight_layout(rect=(0, 0.2 * math.ceil(len(legend) / ncol) / height + 0.02, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fmt_inter(r: dict[str, Any]) -> str:
    """Interactions cell: the mean, and the per-seed values when they differ."""
    if r["unit"] == "none":
        return "0"
    if r["interactions_min"] == r["interactions_max"]:
        return f"{r['interactions_min']} {r['unit']}s"
    return f"{r['interactions_mean']:.1f} {r['unit']}s ({r['interactions']})"


def _braces(items: list[Any]) -> str:
    """``{a,b}`` for a shell brace list, the item itself for one."""
    words = [str(x) for x in items]
    return words[0] if len(words) == 1 else "{" + ",".join(words) + "}"


def commands(rows: list[dict[str, Any]]) -> str:
    """The commands that produce these rows (the arms, budgets and seeds present)."""
    lines = [
        "bash benchmarks/peers/run_all.sh            # everything below, two runs at a time",
        "#   (ARMS=... picks our arms, IMITATION=0 skips imitation's; see run_all.sh)",
        "# which is:",
    ]
    imit = [r for r in rows if r["method"] == "imitation"]
    if imit:
        tasks = [t for t in TASKS if any(r["task"] == t for r in imit)]
        budgets = sorted({int(_budget(r["arm"]) or 0) for r in imit})
        seeds = sorted({r["seed"] for r in imit})
        lines += [
            "bash benchmarks/peers/setup_imitation.sh    # benchmarks/peers/.venv "
            "(imitation 1.0.1)",
            "benchmarks/peers/.venv/bin/python -m benchmarks.peers.run_imitation \\",
            f"    --task {_braces(tasks)} --comparisons {_braces(budgets)} --seed {_braces(seeds)}",
        ]
    ours = [r for r in rows if r["method"] != "imitation"]
    by_arms: dict[tuple[tuple[str, ...], tuple[int, ...]], list[str]] = {}
    for task in TASKS:
        g = [r for r in ours if r["task"] == task]
        if g:
            arms = tuple(sorted({r["arm"] for r in g} - set(RENAMED), key=arm_key))
            seeds_t = tuple(sorted({r["seed"] for r in g}))
            by_arms.setdefault((arms, seeds_t), []).append(task)
    for (arms, seeds_t), tasks in by_arms.items():
        lines += [
            f"python -m benchmarks.peers.run_ours --task {_braces(tasks)} \\",
            f"    --arm {_braces(list(arms))} --seed {_braces(list(seeds_t))}",
        ]
    lines.append("python -m benchmarks.peers.aggregate")
    return "\n".join(lines)


def caveats(summary: list[dict[str, Any]]) -> list[str]:
    """The caveats: fixed ones, and observations stated only where the rows show them."""
    arms_present = {r["arm"] for r in summary}
    out = [
        "- Our outcome functions and the `step-user` step features are the terms of each",
        "  task's cost (chosen knowing the reward's structure, as in `examples/`), so the",
        "  GP maps 2–3 numbers per episode (outcome GP) or per step (step GP) that",
        "  determine the rated return; imitation's reward net learns from raw (s, a), as",
        "  does our `step-flat` arm (the flattened observation and action). That prior is",
        "  part of the method (a user names the features) and a large part of why few",
        "  ratings suffice.",
        "- The raters differ: our `NoisyOracle` rates whole episodes with Gaussian noise",
        "  σ; imitation's `SyntheticGatherer` compares fragments (half episodes) with a",
        "  Boltzmann temperature of 1 on their return difference, which is nearly",
        "  noiseless on Pendulum (returns differ by hundreds) and noisy on Reacher",
        "  (differences of a few units).",
        "- Reacher: imitation's gymnasium 0.29 has Reacher-v4 (11-D observation), ours",
        "  Reacher-v5 (10-D: the constant z of the fingertip-target vector dropped; the",
        "  same reward). The reference arms are run in v5 only.",
        "- imitation samples extra transitions (not trained on) for its fragments; the",
        "  env-steps column counts them. Its pre-training epochs multiplier was reduced",
        "  from its default 200 to 50 for time (see `run_imitation.py`); the number of",
        "  comparisons was not reduced.",
    ]
    seeds = sorted({r["seeds"] for r in summary})
    if len(seeds) == 1:
        out.append(
            f"- {seeds[0]} seed(s) per arm: the goal and the targets compare means; the "
            "per-seed values are in the table."
        )
    else:
        out.append(
            f"- Seeds per arm differ ({min(seeds)}–{max(seeds)}; the n column): the goal and "
            "the targets compare means over the seeds present; the per-seed values are in "
            "the table."
        )
    if "sac-step-user" in arms_present:
        ref = "sac-true" in arms_present
        out.append(
            "- `sac-step-user` (Pendulum): SB3's default SAC hyper-parameters (not the task's "
            "PPO settings), one env, 20,000 steps; its learner runs once per 5 finished "
            "episodes (query loop, refit, relabelling of the replay buffer). Its gap is "
            "measured against "
            + (
                "SAC on the true reward (`sac-true`)."
                if ref
                else "PPO on the true reward (no `sac-true` rows; see † under the table)."
            )
        )
    for task in TASKS:
        s = {r["arm"]: r for r in summary if r["task"] == task}
        imit = sorted((r for r in s.values() if _budget(r["arm"]) is not None), key=_imit_key)
        rets = [r["return_mean"] for r in imit]
        if len(imit) > 2 and any(b < a for a, b in zip(rets, rets[1:], strict=False)):
            per = ", ".join(f"{_budget(r['arm'])}: {r['return_mean']:.1f}" for r in imit)
            extra = ", ".join(
                f"{_budget(r['arm'])}: {r['env_steps_mean'] - r['ppo_timesteps']:,}" for r in imit
            )
            out.append(
                f"- Observed, not investigated: imitation on {task} is not monotone in the "
                f"budget (mean true return per comparisons: {per}). Its extra sampled "
                f"transitions per run (`generate_trajectories`), per comparisons: {extra}."
            )
        if "pi" in s:
            pi = [int(x) for x in s["pi"]["interactions"].split()]
            few = sum(x <= 2 for x in pi)
            if few:
                out.append(
                    f"- Observed on {task}: PI stopped after at most 2 ratings in {few} of "
                    f"{len(pi)} runs (ratings per seed: {s['pi']['interactions']}; presumably "
                    "the GP fitted to 2 ratings puts σ(o)/√β below the threshold 1.1 "
                    "everywhere, so the paper's rule never fires again; not investigated)."
                )
        if (
            task == "reacher"
            and {"initial", "random", "true"} <= set(s)
            and s["initial"]["return_mean"] > s["random"]["return_mean"]
        ):
            init, rand, true = (s[a]["return_mean"] for a in ("initial", "random", "true"))
            out.append(
                "- Reacher's untrained deterministic policy (small actions: the arm barely "
                f"moves) scores {init:.1f}, far above random actions ({rand:.1f}), and only "
                f"{true - init:.1f} units below PPO on the true reward: the learning signal "
                "on this task is those units."
            )
        flat = [
            a
            for a in OUTCOME_GP
            if a in s
            and s[a]["reward_mode"] == "uniform"
            and not math.isnan(s[a]["gap_closed"])
            and s[a]["gap_closed"] < MIN_GAP
        ]
        if flat:
            t = TASKS[task]
            dense = [
                f"`{a}` {fmt_gap(s[a])}" for a in OURS if a in s and s[a]["reward_mode"] == "dense"
            ]
            out.append(
                f"- {task}: the outcome-GP arms with the uniform reward "
                f"({', '.join(f'`{a}` {fmt_gap(s[a])}' for a in flat)} of the gap) do not "
                f"learn. A rating of the whole {t.episode_length}-step episode, spread "
                f"uniformly over its steps, gives PPO with γ = {t.ppo.get('gamma', 0.99)} no "
                "per-step credit assignment; imitation's per-step reward net gives it, as do "
                "our dense step arms"
                + (f" (gap closed: {', '.join(dense)})." if dense else " (none in these rows).")
            )
    return out


def write_md(summary: list[dict[str, Any]], rows: list[dict[str, Any]], args: Args) -> None:
    """RESULTS.md: table, units, reward modes, goal, targets, set-up, caveats, commands."""
    lines, verdicts = goal(summary)
    machine = args.machine or f"{platform.platform()}, {_cpus()} CPU cores, no GPU"
    imit_rows = [r for r in rows if r["method"] == "imitation"]
    ours_rows = [r for r in rows if r["method"] == "ours"]
    versions_i = imit_rows[0]["versions"] if imit_rows else {}
    versions_o = (ours_rows or rows)[0]["versions"] if rows else {}
    total_wall = sum(r["wall_s"] for r in rows)
    # rows carried over from an earlier results.csv (per seed, walls = that arm's mean)
    carried = sorted({(r["task"], r["arm"]) for r in rows if r.get("rebuilt_from")})
    ran = [r for r in rows if not r.get("rebuilt_from")]
    md = [
        "# Peer comparison: arl_wrappers vs HumanCompatibleAI `imitation` (issue 9)",
        "",
        "An RL agent trained without the task reward, evaluated on the TRUE return (the",
        f"deterministic policy, {EVAL_EPISODES} episodes per seed; the table gives mean ± std",
        "over seeds of those per-seed means) against the number of human interactions.",
        "",
        "**Units.** A *comparison* (imitation) and a *rating* (ours) are different units",
        "of human effort: a comparison asks which of two trajectory fragments is better",
        "(a binary choice, watching two clips); a rating asks for a number for one whole",
        "episode (watching one episode, judging it on a scale). Neither is converted into",
        "the other here: the table and the plot show both in raw counts (one log axis, the",
        "markers saying which unit), and the ≥ 10× goal below is stated in raw counts.",
        "",
        "**Reward modes.** All our arms are rated the same way — one `NoisyOracle` rating",
        "per chosen episode (its true return plus noise) — and differ in what they make",
        "of the ratings for the agent. The outcome-GP arms (`epd`, `pi`: `GPRewardModel`",
        "over the episode's outcome vector o) give it one number per episode, μ(o):",
        "spread uniformly as μ(o)/T over its steps (`uniform`, Pendulum) or put at its",
        "last step (`sparse`, Reacher). The step arms (`step-user`, `step-flat`,",
        "`sac-step-user`) give a reward at every step (`dense`) from the same kind of",
        "episode ratings: `StepRewardModel` is a GP over per-step features ψ(s, a, s′)",
        "whose sum over an episode is what a rating observes, and the agent is rewarded",
        "with its posterior mean at each step (docs/algorithms.md §11). The",
        "`reward_mode` column of results.csv gives each arm's mode.",
        "",
        "## Goal: ≥ 10× fewer human interactions than imitation for the same true return",
        "",
        verdict_line(verdicts),
        "",
        f"Rule, per arm of ours: it counts only where it closed ≥ {100 * MIN_GAP:.0f} % of the",
        "floor → true-reward gap (see the table); then imitation's fewest comparisons among",
        "its budgets whose mean true return is at least ours, divided by our mean ratings,",
        "must be ≥ 10 (where no budget reaches our return, imitation needs more than its",
        "largest budget and the ratio is a lower bound). A task is met where any of our",
        "arms meets it. n: seeds.",
        "",
        *lines,
        "",
        "### Issue 14's absolute targets of the step arms",
        "",
        "Met where the mean true return over seeds reaches the target and no seed used",
        "more ratings (or env steps) than the bound.",
        "",
        *targets(summary),
        "",
        "## Results",
        "",
        "| task | arm | human interactions | true return (mean ± std over seeds) "
        "| gap closed | per-seed returns | env steps | wall s / run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    sac_on_ppo = 0  # env steps of a SAC arm whose gap is against true-reward PPO
    for r in summary:
        gap = fmt_gap(r)
        if r["arm"] in SAC_ARMS and r["gap_reference"] == "true":
            gap += " †"
            sac_on_ppo = max(sac_on_ppo, r["env_steps_max"])
        md.append(
            f"| {r['task']} ({r['env']}) | {r['label']} | {fmt_inter(r)} | "
            f"{r['return_mean']:.1f} ± {r['return_std']:.1f} (n={r['seeds']}) | "
            f"{gap} | {r['returns']} | {r['env_steps_mean']:,} | "
            f"{r['wall_s_mean']:.0f} |"
        )
    md += [
        "",
        "Gap closed: (return − floor) / (true-reward PPO − floor), the task's means, the",
        "floor being the better of the random policy and the untrained PPO policy (on",
        "Reacher the untrained deterministic policy barely moves the arm and scores far",
        "above random actions, so a trained arm must beat it to count as learning); n/a",
        "where the task's rows lack the floor or the true-reward reference.",
    ]
    if sac_on_ppo:
        md += [
            "",
            "† SAC arm: these rows hold no SAC run on the true reward (`sac-true`), so its",
            "gap is measured, like every arm's, against the task's true-reward PPO",
            f"reference ({TASKS['pendulum'].total_timesteps:,} PPO steps; SAC trains "
            f"{sac_on_ppo:,}) and the same floor: how close it gets to that reference, not",
            "to SAC's own ceiling.",
            "",
        ]
    md += [
        "Env steps: the agent's training steps; imitation's row adds the extra transitions",
        "it samples (with the current policy, not trained on) when an iteration's",
        "fragment pairs need more than its buffer holds.",
        "",
        "![true return vs human interactions](peers.png)",
        "",
        "## Set-up",
        "",
        f"- Machine: {machine}. Torch on 1 thread per run, at most two runs at a time"
        " (the machine was shared with other work, so wall times are indicative).",
        (
            f"- Wall time: {args.total_wall_s / 60:.1f} min for the whole benchmark"
            if not carried
            else f"- Wall time: {args.total_wall_s / 60:.1f} min for the {len(ran)} runs made"
        )
        if args.total_wall_s
        else "- Wall time: see the per-run column",
        f"  (sum of per-run training walls {total_wall / 60:.1f} min"
        + (
            f"; of the runs made {sum(r['wall_s'] for r in ran) / 60:.1f} min). Not re-run, "
            "their per-seed rows rebuilt from the previous results.csv (returns to 2 "
            "decimals, each seed given the arm's mean wall): "
            + ", ".join(f"{t}/{a}" for t, a in carried)
            + "."
            if carried
            else ")."
        ),
        f"- imitation's environment: {_versions(versions_i)}.",
        f"- Our environment: {_versions(versions_o)}.",
    ]
    for name, task in TASKS.items():
        ppo = ", ".join(f"{k}={v}" for k, v in task.ppo.items())
        md.append(
            f"- {name}: ours {task.env_ours}, imitation {task.env_imitation}; "
            f"{task.total_timesteps:,} PPO steps ({task.n_rollouts} rollouts of "
            f"{task.n_envs} envs × {task.ppo['n_steps']}); PPO {ppo}; oracle noise σ = "
            f"{task.noise_std} (return units); imitation fragment length "
            f"{task.fragment_length} (episode {task.episode_length})."
        )
    md += [
        "- imitation arm: `PreferenceComparisons` with `RandomFragmenter`,",
        "  `SyntheticGatherer()` defaults (Boltzmann-rational: P(f1 ≻ f2) =",
        "  σ(R(f1) − R(f2)) over the fragments' undiscounted true returns, temperature 1,",
        "  0/1 labels sampled), `BasicRewardNet` on (s, a) with a `RunningNorm` input",
        "  layer, `BasicRewardTrainer` defaults (1 epoch per iteration, lr 1e-3, batch",
        "  32), `initial_comparison_frac=0.1`, `initial_epoch_multiplier=50` (default 200,",
        "  reduced for time), hyperbolic query schedule, one iteration per two PPO",
        "  rollouts (PPO trains exactly the step budget); the PPO agent that",
        "  `AgentTrainer` trained on the learned reward is evaluated.",
        "- our outcome-GP arms (`epd`, `pi`): `OutcomeWrapper(outcome_fn)` +",
        "  `ActiveRewardCallback(bootstrap_truncated=False)`, Pendulum `reward='uniform'`",
        "  (μ(o)/T per step: γ = 0.9 hides a terminal reward), Reacher `reward='sparse'`",
        "  (μ(o) at the last step); `GPRewardModel` defaults, `EPD(kappa=0.02,",
        "  epsilon=0.5)` or `PI(xi=0.01, threshold=1.1)`, `NoisyOracle` on the episode's",
        "  true return with Gaussian noise σ as above; one learner iteration per PPO",
        "  rollout; no rating budget. Outcomes: Pendulum (mean θ², mean θ̇², mean u²);",
        "  Reacher (mean `reward_dist`, Σ `reward_ctrl`).",
        "- our step arms (`step-user`, `step-flat`: PPO as above):",
        "  `OutcomeWrapper(step_features=...)` + `ActiveRewardCallback(",
        "  bootstrap_truncated=False)` with `reward='dense'` (the step model's mean at",
        "  every step, every stored step relabelled after each refit); `StepRewardModel`",
        "  defaults (a rating observes the sum over the episode's steps), `EPD(kappa=0.02,",
        "  epsilon=0.5)`, the same `NoisyOracle`; one learner iteration per PPO rollout;",
        "  at most `max_queries` ratings: Pendulum 30 (`step-user`) and 100",
        "  (`step-flat`), Reacher 20 (`step-user`). Step features: `step-user` the",
        "  user's — Pendulum (θ², θ̇², u²), Reacher (fingertip–target distance after the",
        "  step, ‖a‖²); `step-flat` (Pendulum only) the default `FlatStepFeatures`",
        "  (the flattened observation and action). Reacher's `step-user` model fits",
        "  with the library's hyper-priors (`hyperpriors=GP_PRIORS`, MAP): with ML-II its",
        "  seed 0 stopped after 4 ratings with lengthscales collapsed to 0.02 (row",
        "  `step-user-ml`); the Pendulum arms fit by ML-II.",
        "- `step-cmp` (Reacher, issue 17): `step-user` with comparisons instead of",
        "  ratings (`query='comparison'`): the learner asks which of two of the",
        "  rollout's episodes is better, chosen by `PairEPD(kappa=0.02, epsilon=0.5)`",
        "  over the rollout's pairs; `NoisyOracle.compare` answers by comparing two",
        "  noisy perceptions of the true returns (each + N(0, σ²), σ = 1: Thurstone,",
        "  P(a ≻ b) = Φ(ΔR/√2)); the same `StepRewardModel` (with `GP_PRIORS`) learns",
        "  from the comparisons alone, its comparison noise β_c held at the default",
        "  `comparison_noise=1.0` (with no rating the internal units are return",
        "  units, so β_c = σ² = 1 is the oracle's own noise); at most 100 comparisons",
        "  (`tasks.STEP_BUDGETS`), no per-iteration cap.",
        "- `sac-step-user` (Pendulum only): SB3's `SAC('MlpPolicy')` defaults on one env,",
        "  20,000 steps, with the `step-user` features, model, acquisition and oracle, at",
        "  most 30 ratings; one learner iteration per 5 finished episodes",
        "  (`refit_every=5`), relabelling the whole replay buffer after each refit.",
        "- Reacher, every arm (ours, imitation, true-reward PPO): the normalised time t/T",
        "  appended to the observation (as `examples/sb3_ppo_reacher.py` does; gymnasium",
        "  0.29 lacks `normalize_time`, so `run_imitation.py` computes the same feature).",
        "",
        "## Caveats",
        "",
        *caveats(summary),
        "",
        "## Commands",
        "",
        "```bash",
        commands(rows),
        "```",
        "",
    ]
    (Path(args.dest) / "RESULTS.md").write_text("\n".join(md))


def _cpus() -> int:
    import os

    return os.cpu_count() or 0


def _versions(v: dict[str, str]) -> str:
    return ", ".join(f"{k} {x}" for k, x in v.items()) or "n/a"


def main(args: Args) -> list[dict[str, Any]]:
    """Read the rows, write the three outputs into ``args.dest``; return the summary."""
    rows = load_rows(Path(args.out_dir))
    if not rows:
        raise SystemExit(f"no rows under {args.out_dir}")
    unknown = sorted({r["task"] for r in rows} - set(TASKS))
    if unknown:
        print(f"warning: rows of unknown tasks ignored: {', '.join(unknown)}")
    summary = summarise(rows)
    dest = Path(args.dest)
    dest.mkdir(parents=True, exist_ok=True)
    write_csv(summary, dest / "results.csv")
    plot(summary, dest / "peers.png")
    write_md(summary, rows, args)
    lines, verdicts = goal(summary)
    print(verdict_line(verdicts).replace("**", ""))
    for line in lines + targets(summary):
        print(line.replace("**", ""))
    for r in summary:
        print(
            f"{r['task']:9s} {r['arm']:15s} {fmt_inter(r):32s} "
            f"{r['return_mean']:9.2f} ± {r['return_std']:7.2f}  (n={r['seeds']})"
        )
    if any(math.isnan(r["return_mean"]) for r in summary):
        print("warning: NaN returns in the summary")
    print(f"wrote {dest / 'results.csv'}, {dest / 'RESULTS.md'}, {dest / 'peers.png'}")
    return summary


if __name__ == "__main__":
    main(parse_args(Args))
