"""Aggregate the peer-comparison rows into results.csv, RESULTS.md and peers.png.

Run from the repository root (main environment)::

    python -m benchmarks.peers.aggregate

Reads every ``benchmarks/peers/out/*.json`` row (``run_imitation.py``,
``run_ours.py``), groups them by (task, arm), and writes

- ``benchmarks/peers/results.csv``: per task and arm, the true return (mean and std
  over seeds of the per-seed 20-episode means), the human interactions (mean, min,
  max over seeds) and their unit, env steps, wall time;
- ``benchmarks/peers/RESULTS.md``: the same as a markdown table, the statement that
  a rating and a comparison are different units of human effort, the ≥ 10× goal met
  or missed with the numbers, machine, budgets, wall times and the commands;
- ``benchmarks/peers/peers.png``: true return vs human interactions (log x), one panel
  per task, true-reward PPO and random as horizontal bands (mean ± std).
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

from arl_wrappers._args import parse_args
from benchmarks.peers.tasks import EVAL_EPISODES, TASKS

HERE = Path(__file__).resolve().parent
ARM_ORDER = [
    "random",
    "initial",
    "true",
    "imitation-50",
    "imitation-200",
    "imitation-1000",
    "epd",
    "pi",
]
LABELS = {
    "random": "random policy (lower reference)",
    "initial": "untrained PPO policy (every arm's start)",
    "true": "PPO on the true reward (upper reference)",
    "imitation-50": "imitation PreferenceComparisons, 50 comparisons",
    "imitation-200": "imitation PreferenceComparisons, 200 comparisons",
    "imitation-1000": "imitation PreferenceComparisons, 1000 comparisons",
    "epd": "ours, EPD + NoisyOracle ratings",
    "pi": "ours, PI + NoisyOracle ratings",
}
COMMANDS = """\
bash benchmarks/peers/run_all.sh            # everything below, two runs at a time
# which is:
bash benchmarks/peers/setup_imitation.sh    # benchmarks/peers/.venv (imitation 1.0.1)
benchmarks/peers/.venv/bin/python -m benchmarks.peers.run_imitation \\
    --task {pendulum,reacher} --comparisons {50,200,1000} --seed {0,1,2}
python -m benchmarks.peers.run_ours --task {pendulum,reacher} \\
    --arm {epd,pi,true,initial,random} --seed {0,1,2}
python -m benchmarks.peers.aggregate"""


@dataclass
class Args:
    """Aggregate benchmarks/peers/out/*.json into results.csv, RESULTS.md, peers.png."""

    rows: str = str(HERE / "out")
    """folder of the JSON rows"""
    csv: str = str(HERE / "results.csv")
    """summary CSV to write"""
    md: str = str(HERE / "RESULTS.md")
    """markdown report to write"""
    png: str = str(HERE / "peers.png")
    """plot to write"""
    total_wall_s: float = 0.0
    """wall time of the whole benchmark (run_all.sh passes it; 0: not stated)"""
    machine: str = ""
    """machine description for the report (empty: platform + CPU count)"""


def load_rows(folder: Path) -> list[dict[str, Any]]:
    """All JSON rows under ``folder``."""
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One summary per (task, arm): means and stds over seeds."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["arm"]), []).append(r)
    out = []
    for task in TASKS:
        for arm in ARM_ORDER:
            g = sorted(groups.get((task, arm), []), key=lambda r: r["seed"])
            if not g:
                continue
            ret = np.array([r["true_return"] for r in g])
            inter = np.array([r["interactions"] for r in g], dtype=float)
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
                }
            )
    for task in TASKS:
        ref = {r["arm"]: r["return_mean"] for r in out if r["task"] == task}
        for r in out:
            if r["task"] == task:
                r["gap_closed"] = _gap(r["return_mean"], _floor(ref), ref.get("true"))
    return out


def _floor(ref: dict[str, float]) -> float | None:
    """The lower reference: the better of the random and the untrained policy."""
    vals = [ref[a] for a in ("random", "initial") if a in ref]
    return max(vals) if vals else None


def _gap(value: float, floor: float | None, true: float | None) -> float:
    """Fraction of the floor → true-reward-PPO gap that ``value`` closes (NaN if unknown)."""
    if floor is None or true is None or true == floor:
        return float("nan")
    return (value - floor) / (true - floor)


#: our arm counts for the goal only where it learned: it closes at least this fraction
#: of the gap between the better of the random and the untrained policy and PPO on the
#: true reward
MIN_GAP = 0.5


def goal(summary: list[dict[str, Any]]) -> tuple[list[str], bool]:
    """The ≥ 10× goal per task: lines for the report and whether any task meets it.

    For each of our arms (EPD, PI): the fewest imitation comparisons among the budgets
    whose mean true return is at most ours (imitation reached ours' return "for the
    same true return" only where its mean is ≥ ours; if no imitation budget reaches our
    return, imitation needed more than 1000 comparisons). The ratio is imitation's
    comparisons over our mean ratings; met when ≥ 10 and our arm learned (closed at
    least ``MIN_GAP`` of the floor → true-reward gap: matching imitation where neither
    learned says nothing).
    """
    lines, met_any = [], False
    for task in TASKS:
        s = {r["arm"]: r for r in summary if r["task"] == task}
        imit = [s[a] for a in ARM_ORDER if a.startswith("imitation") and a in s]
        for arm in ("epd", "pi"):
            if arm not in s or not imit:
                continue
            ours = s[arm]
            matching = [r for r in imit if r["return_mean"] >= ours["return_mean"]]
            ratings = max(ours["interactions_mean"], 1e-9)
            learned = ours["gap_closed"] >= MIN_GAP
            head = (
                f"- {task} / {arm.upper()}: ours {ours['return_mean']:.1f} ± "
                f"{ours['return_std']:.1f} with {ours['interactions_mean']:.1f} ratings "
                f"(seeds: {ours['interactions']}; {100 * ours['gap_closed']:.0f} % of the "
                f"floor → true-reward gap)"
            )
            if not learned:
                lines.append(
                    f"{head}; our arm closed less than {100 * MIN_GAP:.0f} % of the gap, so "
                    "the comparison does not count for the goal — missed"
                )
                continue
            if matching:
                best = min(matching, key=lambda r: r["interactions_mean"])
                ratio = best["interactions_mean"] / ratings
                met = ratio >= 10
                lines.append(
                    f"{head}; imitation reaches at least that return first at "
                    f"{best['interactions_mean']:.0f} comparisons ({best['return_mean']:.1f} ± "
                    f"{best['return_std']:.1f}): ratio {ratio:.1f}× — "
                    f"{'MET' if met else 'missed'}"
                )
            else:
                top = max(imit, key=lambda r: r["return_mean"])
                ratio = 1000.0 / ratings
                met = ratio >= 10
                lines.append(
                    f"{head}; no imitation budget reaches it (best: {top['return_mean']:.1f} ± "
                    f"{top['return_std']:.1f} at {top['interactions_mean']:.0f} comparisons), "
                    f"so imitation needs > 1000 comparisons: ratio > {ratio:.1f}× — "
                    f"{'MET' if met else 'missed'}"
                )
            met_any = met_any or met
    return lines, met_any


def write_csv(summary: list[dict[str, Any]], path: Path) -> None:
    """The summary rows as CSV."""
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(summary[0]))
        w.writeheader()
        for r in summary:
            w.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items()})


def plot(summary: list[dict[str, Any]], path: Path) -> None:
    """True return vs human interactions, log x, one panel per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in TASKS if any(r["task"] == t for r in summary)]
    fig, axes = plt.subplots(1, len(tasks), figsize=(6.0 * len(tasks), 4.4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        s = {r["arm"]: r for r in summary if r["task"] == task}
        for arm, color in (("true", "tab:green"), ("initial", "tab:olive"), ("random", "tab:gray")):
            if arm in s:
                m, sd = s[arm]["return_mean"], s[arm]["return_std"]
                ax.axhspan(m - sd, m + sd, color=color, alpha=0.2)
                ax.axhline(m, color=color, lw=1.2, label=LABELS[arm])
        imit = [s[a] for a in ARM_ORDER if a.startswith("imitation") and a in s]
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
        for arm, color, marker in (("epd", "tab:blue", "o"), ("pi", "tab:purple", "^")):
            if arm in s:
                r = s[arm]
                ax.scatter(
                    [max(float(x), 0.8) for x in r["interactions"].split()],
                    [float(x) for x in r["returns"].split()],
                    color=color,
                    s=10,
                    alpha=0.5,
                )
                lo = r["interactions_mean"] - r["interactions_min"]
                hi = r["interactions_max"] - r["interactions_mean"]
                ax.errorbar(
                    [max(r["interactions_mean"], 0.8)],
                    [r["return_mean"]],
                    xerr=[[lo], [hi]],
                    yerr=[r["return_std"]],
                    color=color,
                    marker=marker,
                    ms=8,
                    capsize=3,
                    ls="none",
                    label=f"ours, {arm.upper()} (x: ratings, range over seeds)",
                )
        ax.set_xscale("log")
        ax.set_xlabel("human interactions (imitation: comparisons; ours: ratings)")
        ax.set_ylabel(f"true return (deterministic policy, {EVAL_EPISODES} episodes)")
        ax.set_title(f"{task}: {s[next(iter(s))]['env']} (mean ± std over seeds; dots: seeds)")
        ax.grid(alpha=0.3, which="both")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fmt_inter(r: dict[str, Any]) -> str:
    """Interactions cell: the mean, and the per-seed values when they differ."""
    if r["unit"] == "none":
        return "0"
    if r["interactions_min"] == r["interactions_max"]:
        return f"{r['interactions_min']} {r['unit']}s"
    return f"{r['interactions_mean']:.1f} {r['unit']}s ({r['interactions']})"


def write_md(summary: list[dict[str, Any]], rows: list[dict[str, Any]], args: Args) -> None:
    """RESULTS.md: table, unit statement, goal, machine, budgets, wall times, commands."""
    lines, met = goal(summary)
    machine = args.machine or f"{platform.platform()}, {_cpus()} CPU cores, no GPU"
    imit_rows = [r for r in rows if r["method"] == "imitation"]
    ours_rows = [r for r in rows if r["method"] == "ours"]
    versions_i = imit_rows[0]["versions"] if imit_rows else {}
    versions_o = (ours_rows or rows)[0]["versions"] if rows else {}
    total_wall = sum(r["wall_s"] for r in rows)
    md = [
        "# Peer comparison: arl_wrappers vs HumanCompatibleAI `imitation` (issue 9)",
        "",
        "PPO trained without the task reward, evaluated on the TRUE return (the",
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
        "## Goal: ≥ 10× fewer human interactions than imitation for the same true return",
        "",
        f"**{'MET' if met else 'MISSED'}** "
        + ("(on at least one task)" if met else "(on no task)"),
        "",
        *lines,
        "",
        "## Results",
        "",
        "| task | arm | human interactions | true return (mean ± std over seeds) "
        "| gap closed | per-seed returns | env steps | wall s / run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in summary:
        md.append(
            f"| {r['task']} ({r['env']}) | {LABELS[r['arm']]} | {fmt_inter(r)} | "
            f"{r['return_mean']:.1f} ± {r['return_std']:.1f} (n={r['seeds']}) | "
            f"{100 * r['gap_closed']:.0f} % | {r['returns']} | {r['env_steps_mean']:,} | "
            f"{r['wall_s_mean']:.0f} |"
        )
    md += [
        "",
        "Gap closed: (return − floor) / (true-reward PPO − floor), the task's means, the",
        "floor being the better of the random policy and the untrained PPO policy (on",
        "Reacher the untrained deterministic policy barely moves the arm and scores far",
        "above random actions, so a trained arm must beat it to count as learning).",
        "Env steps: PPO's training steps; imitation's row adds the extra transitions it",
        "samples (with the current policy, not trained on) when an iteration's fragment",
        "pairs need more than its buffer holds.",
        "",
        "![true return vs human interactions](peers.png)",
        "",
        "## Set-up",
        "",
        f"- Machine: {machine}. Torch on 1 thread per run, at most two runs at a time"
        " (the machine was shared with other work, so wall times are indicative).",
        f"- Wall time: {args.total_wall_s / 60:.1f} min for the whole benchmark"
        if args.total_wall_s
        else "- Wall time: see the per-run column",
        f"  (sum of per-run training walls {total_wall / 60:.1f} min).",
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
        "- our arms: `OutcomeWrapper` + `ActiveRewardCallback(bootstrap_truncated=False)`,",
        "  Pendulum `reward='uniform'` (μ(o)/T per step: γ = 0.9 hides a terminal reward),",
        "  Reacher `reward='sparse'` (μ(o) at the last step); `GPRewardModel` defaults,",
        "  `EPD(kappa=0.02, epsilon=0.5)` or `PI(xi=0.01, threshold=1.1)`, `NoisyOracle`",
        "  on the episode's true return with Gaussian noise σ as above; one learner",
        "  iteration per PPO rollout. Outcomes: Pendulum (mean θ², mean θ̇², mean u²);",
        "  Reacher (mean `reward_dist`, Σ `reward_ctrl`).",
        "- Reacher, every arm (ours, imitation, true-reward PPO): the normalised time t/T",
        "  appended to the observation (as `examples/sb3_ppo_reacher.py` does; gymnasium",
        "  0.29 lacks `normalize_time`, so `run_imitation.py` computes the same feature).",
        "",
        "## Caveats",
        "",
        "- Our outcome functions are the terms of each task's cost (chosen knowing the",
        "  reward's structure, as in `examples/`), so the GP maps 2–3 numbers that",
        "  determine the rated return; imitation's reward net learns from raw (s, a).",
        "  That prior is part of the method (a user names the outcome features) and a",
        "  large part of why few ratings suffice.",
        "- The raters differ: our `NoisyOracle` rates whole episodes with Gaussian noise",
        "  σ; imitation's `SyntheticGatherer` compares fragments (half episodes) with a",
        "  Boltzmann temperature of 1 on their return difference, which is nearly",
        "  noiseless on Pendulum (returns differ by hundreds) and noisy on Reacher",
        "  (differences of a few units).",
        "- Reacher: imitation's gymnasium 0.29 has Reacher-v4 (11-D observation), ours",
        "  Reacher-v5 (10-D: the constant z of the fingertip-target vector dropped; the",
        "  same reward). The true-reward and random references are run in v5 only.",
        "- imitation samples extra transitions (not trained on) for its fragments; the",
        "  env-steps column counts them. Its pre-training epochs multiplier was reduced",
        "  from its default 200 to 50 for time (see `run_imitation.py`); the number of",
        "  comparisons was not reduced.",
        "- 3 seeds: the goal compares means; the per-seed values are in the table.",
        "- Observed, not investigated: imitation on Pendulum is not monotone in the",
        "  budget (200 comparisons beat 1000). At 1000 it samples about 117k extra",
        "  transitions (`generate_trajectories`, which resets the training env between",
        "  PPO phases); at 200 only 4k.",
        "- Observed: PI stopped after 2 ratings in 5 of 6 runs (presumably the GP fitted",
        "  to 2 ratings puts σ(o)/√β below the threshold 1.1 everywhere, so the paper's",
        "  rule never fires again; not investigated). EPD kept asking (7–15 ratings).",
        "- Reacher's untrained deterministic policy (small actions: the arm barely moves)",
        "  scores about −12.8, far above random actions (−42.7), and only ~4 units below",
        "  PPO on the true reward: the learning signal on this task is those 4 units.",
        "- Pendulum: our arms do not learn (see the gap column). A rating of the",
        "  whole 200-step episode, spread uniformly over its steps, gives PPO with",
        "  γ = 0.9 no per-step credit assignment; imitation's per-step reward net does.",
        "",
        "## Commands",
        "",
        "```bash",
        COMMANDS,
        "```",
        "",
    ]
    Path(args.md).write_text("\n".join(md))


def _cpus() -> int:
    import os

    return os.cpu_count() or 0


def _versions(v: dict[str, str]) -> str:
    return ", ".join(f"{k} {x}" for k, x in v.items()) or "n/a"


def main(args: Args) -> list[dict[str, Any]]:
    """Read the rows, write the three outputs; return the summary."""
    rows = load_rows(Path(args.rows))
    if not rows:
        raise SystemExit(f"no rows under {args.rows}")
    summary = summarise(rows)
    write_csv(summary, Path(args.csv))
    plot(summary, Path(args.png))
    write_md(summary, rows, args)
    for line in goal(summary)[0]:
        print(line)
    for r in summary:
        print(
            f"{r['task']:9s} {r['arm']:15s} {fmt_inter(r):32s} "
            f"{r['return_mean']:9.2f} ± {r['return_std']:7.2f}  (n={r['seeds']})"
        )
    if any(math.isnan(r["return_mean"]) for r in summary):
        print("warning: NaN returns in the summary")
    return summary


if __name__ == "__main__":
    main(parse_args(Args))
