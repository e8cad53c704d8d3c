"""StepRewardModel: fit, per-step reward, EPD and memory at scale; inducing vs exact error.

Run: ``python -m benchmarks.speed.bench_step_model`` (from the repository root);
``--quick`` (or ``--quick true``) for a small smoke run.
Targets (2 CPU threads): a cold fit of 200 rated episodes × 200 steps ≤ 10 s, the
per-step reward ``step_mean`` of 100,000 steps ≤ 0.5 s, EPD over 1,000 candidate
episodes of 200 steps (policy samples = the candidates) ≤ 2 s.

Problem: p = 4 step features on smooth trajectories (ψ_0 ~ N(0, 0.5²), then cumulative
sums of N(0, 0.05²) steps), per-step reward f(ψ) = −‖ψ‖², an episode's rating
Σ_t f(ψ_t) + N(0, σ²) with σ = 5 % of the ratings' std (``aggregate="sum"``). At
200 × 200 = 40,000 rated steps the model (``method="auto"``, ``n_inducing=256``) uses the
inducing construction and fits its hyper-parameters on ≤ ``fit_steps`` (4096) strided
steps.

"Cold fit": a fresh model per repeat (the ratings just added, no previous fit to start
from); BoTorch's optimiser module is imported before the clock starts. Times are medians
over ``--repeats``.

Peak memory: each phase runs in a fresh spawned process; the number reported is the
growth of ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (the process's peak RSS, Linux:
KiB) across the phase, i.e. how far the phase pushed the peak above what the process had
already used for imports and data (tracemalloc does not see torch's allocations).

Error: on a problem the exact construction handles (``--err-episodes`` × ``--err-steps``),
the exact model is fitted, its hyper-parameters are set on an inducing model (M =
``--n-inducing``) on the same data, and the max |Δ mean| and |Δ std| of the predicted
ratings of held-out episodes are reported relative to each episode's prior std (and
|Δ std| relative to the exact posterior std) — once with the held-out episodes observed
by the inducing model (so that its inducing points cover them, as a learner's candidates
are), once without.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import resource
import statistics
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field

import numpy as np
import torch

from arl_wrappers.acquisition import EPD
from arl_wrappers.args import parse_args
from arl_wrappers.step_model import StepRewardModel
from benchmarks.speed._timing import clock

TARGETS = {"fit": 10.0, "step": 0.5, "epd": 2.0}


@dataclass
class Args:
    """Arguments of the step-model benchmark."""

    episodes: int = field(default=200, metadata={"help": "rated episodes of the fit"})
    steps: int = field(default=200, metadata={"help": "steps per episode (fit and EPD)"})
    dim: int = field(default=4, metadata={"help": "p, step-feature dimension"})
    n_step_mean: int = field(default=100_000, metadata={"help": "steps of the step_mean call"})
    candidates: int = field(default=1000, metadata={"help": "candidate episodes of EPD"})
    n_inducing: int = field(default=256, metadata={"help": "M, inducing points"})
    fit_steps: int = field(default=4096, metadata={"help": "fit_steps of the model"})
    err_episodes: int = field(default=40, metadata={"help": "episodes of the error check"})
    err_steps: int = field(default=50, metadata={"help": "steps per episode of the error check"})
    repeats: int = field(default=3, metadata={"help": "repeats per timing (median reported)"})
    threads: int = field(default=2, metadata={"help": "torch threads"})
    device: str = field(
        default="cuda" if torch.cuda.is_available() else "cpu", metadata={"help": "torch device"}
    )
    seed: int = field(default=0, metadata={"help": "data seed"})
    quick: bool = field(default=False, metadata={"help": "a small smoke run"})


QUICK = {
    "episodes": 20,
    "steps": 50,
    "n_step_mean": 10_000,
    "candidates": 100,
    "err_episodes": 10,
    "err_steps": 20,
    "repeats": 1,
}


def trajectories(rng: np.random.Generator, n: int, t: int, p: int) -> np.ndarray:
    """``(n, t, p)`` smooth trajectories: a random start plus a random walk of small steps."""
    start = rng.normal(0.0, 0.5, size=(n, 1, p))
    return start + np.cumsum(rng.normal(0.0, 0.05, size=(n, t, p)), axis=1)


def step_reward(psi: np.ndarray) -> np.ndarray:
    return -(psi**2).sum(-1)


def rated(rng: np.random.Generator, n: int, t: int, p: int) -> tuple[np.ndarray, np.ndarray]:
    x = trajectories(rng, n, t, p)
    truth = step_reward(x).sum(1)
    noise = 0.05 * float(truth.std()) if n > 1 else 1.0
    return x, truth + noise * rng.standard_normal(n)


def new_model(args: Args, x: np.ndarray, y: np.ndarray, **kw) -> StepRewardModel:
    kw = {"n_inducing": args.n_inducing, "fit_steps": args.fit_steps, **kw}
    model = StepRewardModel(args.dim, seed=args.seed, device=args.device, **kw)
    model.add(x, y)
    return model


def _peak_kib() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _median(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = clock()
        out = fn()
        times.append(clock() - t0)
    return statistics.median(times), out


def _phase(name: str, args: Args, path: str, queue: mp.Queue) -> None:
    """One measurement in this (fresh) process: (seconds, peak-RSS growth MiB, extra).

    The fit phase saves its last fitted model to ``path``; the others load it.
    """
    torch.set_num_threads(args.threads)
    import botorch.optim.fit  # noqa: F401 - imported before any clock starts

    rng = np.random.default_rng(args.seed)
    x, y = rated(rng, args.episodes, args.steps, args.dim)
    extra: dict[str, object] = {}
    if name == "fit":
        models = [new_model(args, x, y) for _ in range(args.repeats)]
        it = iter(models)
        base = _peak_kib()
        seconds, out = _median(lambda: next(it).fit(), args.repeats)
        grow = _peak_kib() - base
        extra = {"inducing": models[-1].uses_inducing, "mll": out["mll"]}
        models[-1].save(path)
    else:
        model = StepRewardModel.load(path)
        if name == "step":
            psi = trajectories(rng, 1, args.n_step_mean, args.dim)[0]
            model.step_mean(psi[:10])  # the per-step coefficients are cached at first use
            base = _peak_kib()
            seconds, _ = _median(lambda: model.step_mean(psi), args.repeats)
            grow = _peak_kib() - base
        else:  # epd
            cand = trajectories(rng, args.candidates, args.steps, args.dim)
            acq = EPD()
            base = _peak_kib()
            seconds, scores = _median(lambda: acq.score(model, cand), args.repeats)
            grow = _peak_kib() - base
            extra = {"max": float(scores.max()), "nonzero": int((scores > 1e-9).sum())}
    queue.put((seconds, grow / 1024.0, extra))


def run_phase(name: str, args: Args, path: str) -> tuple[float, float, dict]:
    ctx = mp.get_context("spawn")
    queue: mp.Queue = ctx.Queue()
    proc = ctx.Process(target=_phase, args=(name, args, path, queue))
    proc.start()
    out = queue.get()
    proc.join()
    return out


def error_check(args: Args) -> dict[str, object]:
    """Inducing vs exact with the exact fit's hyper-parameters, on held-out episodes.

    Two inducing models: one that observed the held-out episodes (``observe``: the
    inducing points are chosen among rated *and* observed steps, as for a learner's
    candidates) and one that did not (held-out steps away from every inducing point).
    """
    rng = np.random.default_rng(args.seed + 1)
    x, y = rated(rng, args.err_episodes, args.err_steps, args.dim)
    q = trajectories(rng, args.err_episodes, args.err_steps, args.dim)
    exact = new_model(args, x, y, method="exact")
    t0 = clock()
    exact.fit()
    t_exact = clock() - t0
    me, se = exact.predict(q)
    prior = exact._prior_variance(exact._scale_x(exact.as_outcomes(q))).sqrt() * exact.rating_scale
    rows = {}
    for observed in (True, False):
        approx = StepRewardModel(
            args.dim,
            method="inducing",
            n_inducing=args.n_inducing,
            max_iter=1,
            n_restarts=1,
            seed=args.seed,
            device=args.device,
        )
        if observed:
            approx.observe(q)
        approx.add(x, y)
        approx.fit()  # chooses the inducing points; the hyper-parameters are replaced below
        approx.set_hyperparameters(
            lengthscale=exact.lengthscale, outputscale=exact.outputscale, noise=exact.noise
        )
        mi, si = approx.predict(q)
        rows[observed] = (
            float(((me - mi).abs() / prior).max()),
            float(((se - si).abs() / prior).max()),
            float(((se - si).abs() / se).max()),
        )
    return {
        "rows": rows,
        "prior": float(prior.median()),
        "post": float(se.median()),
        "fit_exact": t_exact,
        "hypers": (exact.lengthscale.numpy().round(3).tolist(), exact.outputscale, exact.noise),
    }


def main(args: Args) -> None:
    if args.quick:
        for key, value in QUICK.items():
            setattr(args, key, value)
    torch.set_num_threads(args.threads)
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(
        f"torch {torch.__version__}, torch threads={args.threads}, p={args.dim}, "
        f"M={args.n_inducing}, fit_steps={args.fit_steps}"
    )
    print(f"load before: {load}")
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "fitted.pt")
        fit_s, fit_mem, fit_x = run_phase("fit", args, path)
        step_s, step_mem, _ = run_phase("step", args, path)
        epd_s, epd_mem, epd_x = run_phase("epd", args, path)
    err = error_check(args)
    rated_steps = args.episodes * args.steps
    print()
    print("| measurement | time (s) | target (s) | peak RSS growth (MiB) | notes |")
    print("|---|---|---|---|---|")
    mode = "inducing" if fit_x["inducing"] else "exact"
    print(
        f"| cold fit, {args.episodes} episodes × {args.steps} steps ({rated_steps:,} steps) "
        f"| {fit_s:.2f} | ≤ {TARGETS['fit']:g} | {fit_mem:.0f} | {mode}, "
        f"mll/datum {fit_x['mll']:.3f} |"
    )
    print(
        f"| step_mean, {args.n_step_mean:,} steps | {step_s:.3f} | ≤ {TARGETS['step']:g} "
        f"| {step_mem:.0f} | |"
    )
    print(
        f"| EPD, {args.candidates:,} candidate episodes × {args.steps} steps "
        f"| {epd_s:.2f} | ≤ {TARGETS['epd']:g} | {epd_mem:.0f} | max {epd_x['max']:.3g} nats, "
        f"{epd_x['nonzero']} > 1e-9 |"
    )
    print()
    print(
        f"Inducing (M = {args.n_inducing}) vs exact, {args.err_episodes} × {args.err_steps} steps, "
        f"exact fit {err['fit_exact']:.2f} s, same hyper-parameters:"
    )
    print()
    print(
        "| held-out episodes | max abs Δmean / prior std | max abs Δstd / prior std "
        "| max abs Δstd / posterior std |"
    )
    print("|---|---|---|---|")
    for observed, label in ((True, "observed (in the inducing pool)"), (False, "not observed")):
        dm, ds, dp = err["rows"][observed]
        print(f"| {args.err_episodes}, {label} | {dm:.2e} | {ds:.2e} | {dp:.2e} |")
    print()
    ls, os_, noise = err["hypers"]
    print(
        f"(median prior std {err['prior']:.3g}, median posterior std {err['post']:.3g}; "
        f"exact fit: lengthscale {ls}, outputscale {os_:.3g}, noise {noise:.3g})"
    )
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"load after: {load}")


def _argv(argv: list[str]) -> list[str]:
    """A bare ``--quick`` means ``--quick true`` (the house parser wants a value)."""
    out = []
    for i, arg in enumerate(argv):
        out.append(arg)
        if arg == "--quick" and (i + 1 == len(argv) or argv[i + 1].startswith("--")):
            out.append("true")
    return out


if __name__ == "__main__":
    main(parse_args(Args, _argv(sys.argv[1:])))
