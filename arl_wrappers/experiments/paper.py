"""The paper's experiments (Daniel et al., Section 6) as :class:`Experiment` configs.

Shared five-link base (measured to work on these 2-core machines): 50 rollouts per
iteration, 40 iterations, REPS ε = 0.5 with a diagonal Gaussian N(0, I) over the 100
DMP weights, the programmed expert's noise σ = 20, history limited to the current
iteration and sparse sampling unless the figure lifts them, PI/EI/UCB/Hedge with the
query threshold λ = 1.1 unless the figure varies it, PI with ξ = 0.5 (:data:`PI_XI`).
``--quick`` runs 3 iterations of 12 rollouts (seconds per run) for smoke tests.
Fig. 7 (programmed vs human expert) needs people; ``fig7_raters`` compares the noisy
oracle with the simulated imperfect raters of :mod:`arl_wrappers.oracle` instead.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from arl_wrappers.experiments.runner import Experiment, Method

__all__ = [
    "EPD_PAPER",
    "EXPERIMENTS",
    "GP_PRIORS",
    "PAIRS_PER_ITERATION",
    "PAIR_BUDGET",
    "PANEL_NOISE",
    "PI_PAPER",
    "PI_XI",
    "RATERS",
    "get_experiment",
]

_FL = {"task": "five_link", "iterations": 40, "samples": 50}


#: PI's exploration margin ξ (rating-std units). With Hoffman et al.'s ξ = 0.01 PI
#: stalls on five-link: after the first fit (2 ratings, ARD lengthscales ~0.04 rad)
#: the rated incumbent, itself a candidate, has PI ≈ 0.5 and beats every unrated
#: outcome, so sparse sampling stops in every later iteration (measured: 2 ratings,
#: final reward 704 +- 140, 3/3 seeds). ξ = 0.5 lowers the incumbent's score (its
#: σ is small) and PI queries again (probe, 2 seeds: 987 +- 6 with 118 ratings).
PI_XI = 0.5


#: Weak log-normal hyper-priors (``(loc, scale)`` of log θ in the GP's internal units:
#: outcomes scaled by the std of all observed outcomes, ratings standardised) for the
#: "with priors" curves (MAP instead of the paper's ML-II): lengthscale median e = 2.7
#: outcome stds (95 %: 0.6-12), output variance median 1, noise variance median 0.2 of
#: the ratings' variance (95 %: 0.03-1.4). They keep a fit to 2-5 ratings from putting
#: everything into noise or into extreme lengthscales (PI's stall, see REPRODUCTION.md).
#: Chosen once from a probe of eight candidates on Table 2's 1-VP task (5 ratings; the
#: best of the first four, REPRODUCTION.md) and not tuned per experiment.
GP_PRIORS: dict[str, tuple[float, float]] = {
    "lengthscale": (1.0, 0.75),
    "outputscale": (0.0, 1.0),
    "noise": (-1.6094379124341003, 1.0),  # log 0.2
}


def _priors(method: Method) -> Method:
    """``method`` with :data:`GP_PRIORS` on its GP, labelled "(priors)"."""
    return replace(
        method,
        label=f"{method.label} (priors)",
        options={**method.options, "hyperpriors": GP_PRIORS},
    )


def _pi(label: str, lam: float, **kw: object) -> Method:
    params = {"threshold": lam, "xi": PI_XI}
    return Method(label, acquisition="pi", params=params, **kw)  # type: ignore[arg-type]


def _epd(label: str, kappa: float, strategy: str = "sigma", **kw: object) -> Method:
    return Method(
        label,
        acquisition="epd",
        params={"kappa": kappa, "strategy": strategy, "n_samples": 10},
        **kw,  # type: ignore[arg-type]
    )


#: The paper's protocol (issue 19) for PI and EI: the incumbent f(o*) is the best
#: rating in D ("o* is the best sample in the training set"), σ(o) is the predictive
#: std of a rating (β included, as the paper's σ), and ξ = 0.01 (Hoffman et al.'s
#: value, which the paper quotes). Today's curves (posterior-mean incumbent, latent σ,
#: ξ = 0.5) are the variant kept under the old experiment names.
PI_PAPER: dict[str, object] = {"xi": 0.01, "incumbent": "rating", "observation_noise": True}

#: The paper's protocol for EPD: the human noise removed from the fantasised rating's
#: spread (Section 4.1: μ ± (σ − √β)) and, for the Monte-Carlo strategy, new draws on
#: every call.
EPD_PAPER: dict[str, object] = {"remove_human_noise": True, "fresh_draws": True}

#: κ values of the tuning search (paper Section 6.1: κ and λ are chosen so that EPD's
#: and PI's learning curves match, then their queries are compared)
KAPPA_SEARCH_FIVE_LINK = (0.005, 0.01, 0.02, 0.04)
KAPPA_SEARCH_PENDULUM = (0.0005, 0.001, 0.002, 0.005)


def _pi_paper(label: str, lam: float, **kw: object) -> Method:
    return Method(label, acquisition="pi", params={"threshold": lam, **PI_PAPER}, **kw)  # type: ignore[arg-type]


def _epd_paper(label: str, kappa: float, strategy: str = "sigma", **kw: object) -> Method:
    params = {"kappa": kappa, "strategy": strategy, "n_samples": 10, **EPD_PAPER}
    return Method(label, acquisition="epd", params=params, **kw)  # type: ignore[arg-type]


def _hireps(method: Method) -> Method:
    """``method`` on the swing-up's HiREPS learner (100 options, 3 warm-up iterations)."""
    return Method(
        method.label,
        learner="hireps",
        acquisition=method.acquisition,
        params=method.params,
        max_queries=method.max_queries,
        options={
            **method.options,
            "n_options": 100,
            "warmup_iterations": 3,
            "warmup_samples": 100,
        },
    )


#: Table 2's budget: 30 iterations x 30 rollouts (quick: 2 x 10), shown as a table
_TABLE2 = {
    "iterations": 30,
    "samples": 30,
    "quick_iterations": 2,
    "quick_samples": 10,
    "kind": "table",
}


def _table2(task: str, n_vp: int, paper: str) -> Experiment:
    methods = []
    for k in (5, 10, 20):
        methods.append(_pi(f"ARL {k} UI", 1.1, max_queries=k))
    for k in (5, 10, 20):
        methods.append(_epd(f"ARL-EPD {k} UI", 0.02, max_queries=k))
    for k in (5, 10, 20):
        methods.append(Method(f"IRL {k} UI", learner="irl", acquisition="none", max_queries=k))
    methods += [_priors(methods[0]), _priors(methods[3])]
    return Experiment(
        name=f"table2_via{n_vp}",
        title=f"Table 2: ARL (PI; EPD) vs MaxEnt IRL, {n_vp} via point(s)",
        task=task,
        methods=tuple(methods),
        **_TABLE2,  # type: ignore[arg-type]
        paper=paper,
    )


def _arl_5_10() -> list[Method]:
    """Table 2's ARL rows after 5 and 10 ratings: PI 5, PI 10, EPD 5, EPD 10."""
    methods = [_pi(f"ARL {k} UI", 1.1, max_queries=k) for k in (5, 10)]
    return methods + [_epd(f"ARL-EPD {k} UI", 0.02, max_queries=k) for k in (5, 10)]


def _table2_reading(name: str, task: str, noise_std: float, reading: str) -> Experiment:
    """Table 2 (1 VP) under another paper-consistent reading of the unstated via-point
    reward or noise (issue 19): ARL with PI and EPD after 5 and 10 ratings."""
    methods = _arl_5_10()
    methods += [_priors(methods[0]), _priors(methods[2])]
    return Experiment(
        name=name,
        title=f"Table 2, 1 via point, {reading}: ARL (PI; EPD) after 5 and 10 ratings",
        task=task,
        methods=tuple(methods),
        noise_std=noise_std,
        **_TABLE2,  # type: ignore[arg-type]
        paper="ARL 995+-2.48 / 999+-0.25 after 5 / 10 UIs (reward and noise not stated)",
    )


def _isotropic(method: Method) -> Method:
    """``method`` with one GP lengthscale for all outcome dimensions (``ard=False``)."""
    return replace(
        method, label=f"{method.label} (isotropic)", options={**method.options, "ard": False}
    )


def _on(task: str, reading: str, method: Method) -> Method:
    """``method`` on another task of the same experiment, its label naming the reading."""
    return replace(method, label=f"{method.label} [{reading}]", task=task)


def _table2_kernels() -> Experiment:
    """Table 2 (1 VP), issue 19: ARL with the IRL baseline's features [|o|, o²]
    (task via1_features), and an isotropic kernel under the cone and squared readings
    (noise 20); every row also reports the best rollout (``best_rollout_true_reward``)."""
    base = _arl_5_10()
    methods: list[Method] = []
    readings = (("via1_features", "features"), ("via1", "cone"), ("via1_squared", "squared"))
    for task, reading in readings:
        rows = [_isotropic(m) for m in base]
        if task == "via1_features":
            rows = base + rows
        rows += [_priors(rows[0]), _priors(rows[2])]
        methods += [_on(task, reading, m) for m in rows]
    return Experiment(
        name="table2_kernels",
        title="Table 2, 1 via point: ARL on IRL's features, isotropic vs ARD kernel",
        task="via1",
        methods=tuple(methods),
        **_TABLE2,  # type: ignore[arg-type]
        paper="ARL 995+-2.48 / 999+-0.25 after 5 / 10 UIs (reward and noise not stated)",
    )


#: Fig. 7 substitute: the imperfect raters compared with the noisy oracle (each also
#: adds the expert's N(0, 20²) noise). Five-link's true reward lies in [0, 1000]; the
#: initial search distribution's rollouts score 242-984 (median 504, 25 % below 416).
RATERS: dict[str, dict[str, object]] = {
    # passes over clearly bad attempts (about a fifth of the first iteration's rollouts)
    "skip": {"kind": "skip", "skip_below": 400.0},
    # one rating in ten is a slip: a uniform draw from the scale, unrelated to the episode
    "mistake": {"kind": "mistake", "mistake_prob": 0.1, "rating_range": (0.0, 1000.0)},
    # answers on an 11-step 0-10 scale (ratings rounded to multiples of 100)
    "quantised": {"kind": "quantised", "levels": 11, "rating_range": (0.0, 1000.0)},
    # compresses the scale: 0.5 R + 250 (the rating noise stays 20: half the signal/noise)
    "biased": {"kind": "biased", "scale": 0.5, "offset": 250.0},
}


def _fig7_raters() -> Experiment:
    methods = [_epd("EPD noisy oracle", 0.02)]
    methods += [_epd(f"EPD {kind} rater", 0.02, options={"rater": r}) for kind, r in RATERS.items()]
    return Experiment(
        name="fig7_raters",
        title="Fig. 7 substitute: noisy oracle vs imperfect raters (EPD kappa=0.02), five-link",
        methods=tuple(methods),
        paper="Fig. 7 (programmed vs human expert): similar learning behaviour; needs people, "
        "so the noisy oracle is compared with simulated imperfect raters instead",
        **_FL,  # type: ignore[arg-type]
    )


#: comparisons asked per iteration at most, and in all. pair-EPD stays above κ for many
#: of the 1225 pairs of 50 samples (an answer carries at most one bit and, with the
#: paper's expert noise σ = 20, much less between close samples): uncapped, seed 0
#: asked 591 comparisons for 962.6; 2 per iteration: 962.5 with 73; 3: 997.7 with 118.
PAIRS_PER_ITERATION = 3
PAIR_BUDGET = 100


def _pairs(label: str, kind: str) -> Method:
    """Comparison queries only: ``kind`` "epd" (pair-EPD κ = 0.02) or "random"."""
    pair: dict[str, object] = {"kind": kind}
    pair.update({"kappa": 0.02} if kind == "epd" else {"threshold": None})
    options = {
        "query": "comparison",
        "pair": pair,
        "max_queries_per_iteration": PAIRS_PER_ITERATION,
    }
    return Method(label, options=options, max_queries=PAIR_BUDGET)


def _free_noise(method: Method) -> Method:
    """``method`` with each rater's comparison noise fitted on its own."""
    options = {**method.options, "tie_comparison_noise": False}
    return replace(method, label=f"{method.label} (free comparison noise)", options=options)


def _comparisons() -> Experiment:
    # each kind under the limits it has alone: ratings uncapped per iteration (as the
    # EPD ratings arm), comparisons PAIRS_PER_ITERATION (as the pair-EPD arms); a shared
    # cap of 3 starved the ratings (seed 9 of the old mix: ML-II collapsed on 12
    # answers, neither kind passed κ again, 471 after 14 answers). The arms with a free
    # comparison noise (tie_comparison_noise=False) fit it on its own: it collapses
    # towards its bound, and the comparisons are trusted as if nearly noiseless.
    mixed = _epd(
        "mixed EPD + pair-EPD",
        0.02,
        options={
            "query": "mixed",
            "pair": {"kind": "epd", "kappa": 0.02},
            "max_queries_per_iteration": {"comparison": PAIRS_PER_ITERATION},
        },
        max_queries=PAIR_BUDGET,
    )
    return Experiment(
        name="comparisons",
        title="Comparisons: pair-EPD vs random pairs vs ratings vs mixed, five-link",
        methods=(
            _pairs("pair-EPD comparisons", "epd"),
            _priors(_pairs("pair-EPD comparisons", "epd")),
            _pairs("random pairs", "random"),
            _epd("EPD ratings", 0.02),
            _priors(_epd("EPD ratings", 0.02)),
            mixed,
            _priors(mixed),
            _free_noise(mixed),
            _free_noise(_priors(mixed)),
        ),
        paper="not in the paper (issue 17): comparisons only reach 980 with <= 100 "
        "comparisons; mixed reaches 980 with fewer interactions than either alone",
        **_FL,  # type: ignore[arg-type]
    )


#: three simulated raters taking turns: noise stds (rating units)
PANEL_NOISE = (5.0, 20.0, 60.0)


def _raters_panel() -> Experiment:
    panel = {"rater": {"kind": "panel", "noise": list(PANEL_NOISE)}}
    ml2 = tuple(
        _epd(label, 0.02, options={**panel, "rater_model": model})
        for label, model in (
            ("EPD per-rater noise", "noise"),
            ("EPD per-rater noise, offset, scale", "affine"),
            ("EPD one noise (pooled)", "pooled"),
        )
    )
    return Experiment(
        name="raters_panel",
        title="Three raters (noise 5 / 20 / 60) taking turns: per-rater noise vs one noise",
        methods=(*ml2, *(_priors(m) for m in ml2)),
        paper="not in the paper (issue 17): the learned noise ranks the raters; the final "
        "reward is at least the pooled model's",
        **_FL,  # type: ignore[arg-type]
    )


def _fig8(name: str, title: str, *arl: Method) -> Experiment:
    """Fig. 8: the ``arl`` methods vs direct BO over ω (PI), 50 queries each, five-link."""
    return Experiment(
        name=name,
        title=title,
        methods=(*arl, Method("BO on omega (PI)", learner="bo", acquisition="pi", max_queries=50)),
        kind="queries",
        paper="BO does not converge within 50 queries; ARL significantly better "
        "after 50 queries (p < 0.05); standard error shown",
        **_FL,  # type: ignore[arg-type]
    )


def _fig12(
    name: str, title: str, epd: Callable[..., Method], suffixes: tuple[str, ...]
) -> Experiment:
    """Fig. 12: EPD's strategies (κ = 0.02) built by ``epd``, labels + ``suffixes``."""
    strategies = (("sigma", "sigma"), ("UCB", "ucb"), ("LCB", "lcb"), ("MC(10)", "mc"))
    return Experiment(
        name=name,
        title=title,
        methods=tuple(
            epd(f"EPD {label}{suffix}", 0.02, strategy)
            for (label, strategy), suffix in zip(strategies, suffixes, strict=True)
        ),
        paper="sigma and LCB fewest queries; UCB more; MC(10) good but expensive",
        **_FL,  # type: ignore[arg-type]
    )


_PENDULUM = {
    "task": "pendulum",
    "iterations": 40,
    "samples": 10,
    "quick_iterations": 3,
    "quick_samples": 10,
    "noise_std": 10.0,
}


def _paper_protocol() -> list[Experiment]:
    """The paper-protocol runs (issue 19), beside today's under the old names."""
    pi_fl = _pi_paper("PI lambda=1.1 (paper)", 1.1)
    fl_search = tuple(_epd_paper(f"EPD kappa={k:g} (paper)", k) for k in KAPPA_SEARCH_FIVE_LINK)
    pi_pendulum = _hireps(_pi_paper("PI lambda=1.1 (paper)", 1.1))
    pendulum_search = tuple(
        _hireps(_epd_paper(f"EPD kappa={k:g} (paper)", k)) for k in KAPPA_SEARCH_PENDULUM
    )
    paper_members = [("pi", PI_PAPER), ("ei", PI_PAPER), ("ucb", {})]
    # the paper's PI without its stall: a rated nominee is passed over, not a stop
    pi_literal = replace(_pi_paper("PI lambda=1.1 (paper, rated excluded)", 1.1), sparse=False)
    grasp_pi = _pi_paper(
        "PI lambda=3 (paper)",
        3.0,
        learner="transfer",
        options={"targets": ("grasp_pestle", "grasp_pestle_failing")},
    )
    return [
        Experiment(
            name="fig10_paper",
            title="Fig. 10, paper protocol: PI (lambda=1.1) vs EPD over a kappa search, five-link",
            methods=(pi_fl, *fl_search, _priors(pi_fl), *(_priors(m) for m in fl_search)),
            paper="similar reward, EPD fewer queries (tuned so the curves match); EPD asks "
            "early and stops after convergence (around episode 400)",
            **_FL,  # type: ignore[arg-type]
        ),
        Experiment(
            name="fig14_paper",
            title="Fig. 14, paper protocol: PI (lambda=1.1) vs EPD over a kappa search, "
            "pendulum swing-up (HiREPS)",
            methods=(
                pi_pendulum,
                *pendulum_search,
                _priors(pi_pendulum),
                *(_priors(m) for m in pendulum_search),
            ),
            paper="EPD slightly better reward with less than half PI's queries",
            **_PENDULUM,  # type: ignore[arg-type]
        ),
        Experiment(
            name="fig4_paper",
            title="Fig. 4, paper protocol: PI, EI, GP-Hedge (selected member's gain), five-link",
            methods=(
                _pi_paper("PI (paper)", 1.1),
                Method("EI (paper)", acquisition="ei", params={"threshold": 1.1, **PI_PAPER}),
                Method(
                    "GP-Hedge (paper)",
                    acquisition="hedge",
                    params={"threshold": 1.1, "portfolio": paper_members, "update": "selected"},
                ),
            ),
            paper="similar asymptotic reward; PI lowest asymptote but fewest queries",
            **_FL,  # type: ignore[arg-type]
        ),
        _fig12(
            "fig12_paper",
            "Fig. 12, paper protocol: EPD strategies with the human noise removed "
            "(kappa=0.02), five-link",
            _epd_paper,
            (" (paper)", " (paper)", " (paper)", " fresh draws (paper)"),
        ),
        _fig8(
            "fig8_paper",
            "Fig. 8, paper protocol: ARL (PI) vs direct BO over omega (PI), 50 queries",
            _pi_paper("ARL (PI, paper)", 1.1, max_queries=50),
            _priors(_pi_paper("ARL (PI, paper)", 1.1, max_queries=50)),
        ),
        Experiment(
            name="grasp_paper",
            title="Sec. 6.3, paper protocol: grasping the box with PI (lambda=3), "
            "10 iterations x 15 rollouts, and the transfer to the pestle",
            task="grasp_box",
            methods=(
                grasp_pi,
                _priors(grasp_pi),
                Method("naive reward (box)", acquisition="naive"),
            ),
            iterations=10,
            samples=15,
            quick_iterations=2,
            quick_samples=8,
            paper="box learned in 3/3 real trials with 6, 12, 27 queries (PI, lambda = 3, "
            "15 samples per iteration, 10 iterations); pestle learned with box ratings only",
        ),
        Experiment(
            name="fig10_literal",
            title="Fig. 10, the paper's PI with rated outcomes excluded from the nominees "
            "(sparse sampling off), five-link",
            methods=(pi_literal, _priors(pi_literal)),
            paper="similar reward to EPD with more queries (the paper's PI does not stall)",
            **_FL,  # type: ignore[arg-type]
        ),
        _fig8(
            "fig8_literal",
            "Fig. 8: ARL (the paper's PI, rated outcomes excluded; EPD) vs direct BO over "
            "omega, 50 queries",
            replace(pi_literal, label="ARL (PI, paper, rated excluded)", max_queries=50),
            _priors(replace(pi_literal, label="ARL (PI, paper, rated excluded)", max_queries=50)),
            _priors(_epd("ARL (EPD)", 0.02, max_queries=50)),
        ),
    ]


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in [
        Experiment(
            name="fig4_acquisition",
            title="Fig. 4: acquisition functions vs vanilla REPS, five-link",
            methods=(
                _pi("PI", 1.1),
                Method("EI", acquisition="ei", params={"threshold": 1.1}),
                Method("GP-UCB", acquisition="ucb", params={"threshold": 1.1}),
                Method("GP-Hedge", acquisition="hedge", params={"threshold": 1.1}),
                Method("vanilla REPS", acquisition="none"),
            ),
            paper="similar asymptotic reward; GP-UCB asks many queries; PI lowest asymptote "
            "but fewest queries; vanilla REPS rates every sample",
            **_FL,  # type: ignore[arg-type]
        ),
        Experiment(
            name="fig5_threshold",
            title="Fig. 5: PI threshold lambda, five-link",
            methods=tuple(_pi(f"PI lambda={lam:g}", lam) for lam in (1.1, 1.3, 1.5, 2.0, 10.0)),
            paper="stable up to 1.3, degrades at 2, fails at 10; 1.5 halves queries vs 1.3",
            **_FL,  # type: ignore[arg-type]
        ),
        Experiment(
            name="fig6_sparse",
            title="Fig. 6: sparse sampling on/off (PI lambda=1.1), five-link",
            methods=(_pi("PI sparse", 1.1), _pi("PI not sparse", 1.1, sparse=False)),
            paper="equal asymptotic reward, sparse needs considerably fewer queries",
            **_FL,  # type: ignore[arg-type]
        ),
        _fig7_raters(),
        _comparisons(),
        _raters_panel(),
        _fig8(
            "fig8_bo",
            "Fig. 8: ARL (PI) vs direct BO over omega (PI), 50 queries, five-link",
            _pi("ARL (PI)", 1.1, max_queries=50),
        ),
        _table2(
            "via1",
            1,
            "ARL 995+-2.48 / 999+-0.25 / 999+-0.25, IRL 983+-3.31 / 977+-6.33 / 984+-3.04 "
            "after 5 / 10 / 20 UIs",
        ),
        _table2(
            "via2",
            2,
            "ARL 970+-13.1 / 998+-1.13 / 999+-0.17, IRL 994+-1.88 / 996+-0.476 / "
            "996+-0.56 after 5 / 10 / 20 UIs",
        ),
        Experiment(
            name="fig9_sb3",
            title="Fig. 9: a second policy learner (SB3 PPO via the callback) vs REPS, 1 VP",
            task="via1",
            methods=(
                _epd("REPS + EPD", 0.02),
                _epd("PPO + EPD", 0.02, learner="sb3"),
            ),
            iterations=30,
            samples=30,
            quick_iterations=2,
            quick_samples=4,
            paper="REPS and BPG (Bayesian policy gradient) both learn the task with ARL "
            "(read off the figure: both approach ~1000)",
        ),
        Experiment(
            name="fig10_epd_vs_pi",
            title="Fig. 10: EPD (kappa=0.02) vs PI (lambda=1.1), five-link",
            methods=(
                _epd("EPD kappa=0.02", 0.02),
                _pi("PI lambda=1.1", 1.1),
                _priors(_epd("EPD kappa=0.02", 0.02)),
                _priors(_pi("PI lambda=1.1", 1.1)),
            ),
            paper="similar reward, EPD fewer queries; PI keeps querying after convergence, "
            "EPD stops (around episode 400)",
            **_FL,  # type: ignore[arg-type]
        ),
        Experiment(
            name="fig11_unconstrained",
            title="Fig. 11: no sparse sampling, full history: EPD (0.02) vs PI (1.5)",
            methods=(
                _epd("EPD kappa=0.02", 0.02, history=None, sparse=False),
                _pi("PI lambda=1.5", 1.5, history=None, sparse=False),
            ),
            paper="both improve; PI needs almost twice as many queries as before, EPD "
            "mostly unaffected",
            **_FL,  # type: ignore[arg-type]
        ),
        _fig12(
            "fig12_epd_strategies",
            "Fig. 12: EPD sampling strategies (kappa=0.02), five-link",
            _epd,
            ("", "", "", ""),
        ),
        Experiment(
            name="fig14_pendulum",
            title="Fig. 14: pendulum swing-up, HiREPS, EPD (kappa=0.001) vs PI (lambda=1.1)",
            methods=tuple(
                _hireps(m)
                for m in (
                    _epd("EPD kappa=0.001", 0.001),
                    _pi("PI lambda=1.1", 1.1),
                    _priors(_epd("EPD kappa=0.001", 0.001)),
                    _priors(_pi("PI lambda=1.1", 1.1)),
                )
            ),
            paper="EPD slightly better reward with less than half PI's queries",
            **_PENDULUM,  # type: ignore[arg-type]
        ),
        Experiment(
            name="grasp_transfer",
            title="Sec. 6.3: grasping the box (EPD) and reward transfer to the pestle",
            task="grasp_box",
            methods=(
                _epd(
                    "EPD",
                    0.02,
                    learner="transfer",
                    options={"targets": ("grasp_pestle", "grasp_pestle_failing")},
                ),
                Method("naive reward (box)", acquisition="naive"),
                Method(
                    "naive reward (pestle, failing start)",
                    acquisition="naive",
                    task="grasp_pestle_failing",
                ),
            ),
            iterations=20,
            samples=30,
            quick_iterations=2,
            quick_samples=8,
            paper="box learned in 3/3 real trials with 6, 12, 27 queries; naive reward "
            "lifts but does not keep orientation; pestle learned with box ratings only "
            "(here also from a failing start: runner.PESTLE_FAILING_PRESHAPE)",
        ),
        *_paper_protocol(),
        _table2_reading("table2_cone5", "via1", 5.0, "the task's reward 1000 - 100 ||o||, noise 5"),
        _table2_reading(
            "table2_squared", "via1_squared", 20.0, "the squared reward 1000 - 100 ||o||^2"
        ),
        _table2_kernels(),
    ]
}


def get_experiment(name: str) -> Experiment:
    """The experiment called ``name`` (see :data:`EXPERIMENTS`)."""
    try:
        return EXPERIMENTS[name]
    except KeyError:
        from arl_wrappers.errors import ConfigurationError

        raise ConfigurationError(
            f"name: unknown experiment {name!r}; expected one of {sorted(EXPERIMENTS)}"
        ) from None
