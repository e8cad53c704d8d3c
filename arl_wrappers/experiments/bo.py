"""Direct Bayesian optimisation of the policy parameters ω (the baseline of Fig. 8).

Instead of a reward model over low-dimensional outcomes plus a policy learner, a GP
over the 100-D DMP weights ω models the expert's rating directly and PI (the paper's
"Both methods used PI") picks the next ω to show the expert: one query per
evaluation. BoTorch's ``SingleTaskGP`` (ARD Matérn-5/2, learned noise, standardised
outcomes) fitted by ``fit_gpytorch_mll`` and its analytic ``ProbabilityOfImprovement``
(``best_f`` = the best posterior mean at the rated points) are used as they are.

The acquisition is maximised over a finite candidate set per step: ``n_candidates``
draws, half from the initial search distribution N(μ₀, σ₀² I) and half local
perturbations N(ω_best, (σ_local)² I) around the incumbent — a 100-D continuous
optimisation of PI with gradient restarts costs far more and PI's maximiser sits at
the incumbent's neighbourhood anyway. The reported "true reward" after q queries is
the noiseless reward of the incumbent (the rated ω with the best posterior mean).
"""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np

__all__ = ["run_bo"]


def run_bo(task: Any, exp: Any, method: Any, seed: int, quick: bool) -> list[dict[str, Any]]:
    """Run direct BO for ``method.max_queries`` queries (None: 50; ``--quick``: at
    most 8); one record per query.

    Options (``method.options``, checked when the :class:`Method` is made): ``n_init``
    (random initial queries, counted in the budget; 5), ``n_candidates`` (1000),
    ``local_std`` (0.3).

    Raises:
        ValueRangeError: ``max_queries`` is not None or an int >= 1.
    """
    import torch
    from botorch.acquisition.analytic import ProbabilityOfImprovement
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from botorch.models.transforms.outcome import Standardize
    from gpytorch.mlls import ExactMarginalLogLikelihood

    from arl_wrappers._validation import check_int
    from arl_wrappers.errors import ValueRangeError

    opts = dict(method.options)
    # None: the default budget; 0 or less is refused (it is not "the default")
    budget = check_int(
        50 if method.max_queries is None else method.max_queries,
        "max_queries",
        error=ValueRangeError,
    )
    if quick:
        budget = min(budget, 8)
    n_init = min(int(opts.get("n_init", 5)), budget)
    n_cand = int(opts.get("n_candidates", 1000 if not quick else 200))
    local_std = float(opts.get("local_std", 0.3))
    env = task.make_env()
    d = env.action_space.shape[0]
    mean0, std0 = task.init(d)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)

    def evaluate(omega: np.ndarray) -> float:
        return float(task.true_reward(env.rollout_batch(omega[None]))[0])

    X = mean0 + std0 * rng.standard_normal((n_init, d))
    true = np.array([evaluate(x) for x in X])
    y = true + exp.noise_std * rng.standard_normal(n_init)
    records: list[dict[str, Any]] = []
    best_idx = int(np.argmax(y))
    for q in range(n_init, budget + 1):
        tx = torch.as_tensor(X, dtype=torch.float64)
        ty = torch.as_tensor(y, dtype=torch.float64).unsqueeze(-1)
        gp = SingleTaskGP(tx, ty, outcome_transform=Standardize(m=1))
        with contextlib.suppress(Exception):  # a failed fit keeps the prior's values
            fit_gpytorch_mll(ExactMarginalLogLikelihood(gp.likelihood, gp))
        with torch.no_grad():
            post_mean = gp.posterior(tx).mean.squeeze(-1).numpy()
        best_idx = int(np.argmax(post_mean))
        lengthscale = (
            gp.covar_module.base_kernel.lengthscale
            if hasattr(gp.covar_module, "base_kernel")
            else gp.covar_module.lengthscale
        )
        records.append(
            {
                "method": method.label,
                "seed": seed,
                "iteration": q - n_init,
                "episodes": q,
                "true_reward": float(true[best_idx]),
                "sample_true_reward": float(true[-1]),
                "learned_reward": float(post_mean[best_idx]),
                "queries": 1 if q > n_init else n_init,
                "total_queries": q,
                "lengthscale": f"{float(lengthscale.detach().mean()):.4g} (mean of {d})",
                "noise": float(gp.likelihood.noise.detach().squeeze()),
            }
        )
        if q == budget:
            break
        half = n_cand // 2
        cand = np.concatenate(
            [
                mean0 + std0 * rng.standard_normal((n_cand - half, d)),
                X[best_idx] + local_std * rng.standard_normal((half, d)),
            ]
        )
        acq = ProbabilityOfImprovement(gp, best_f=float(post_mean[best_idx]))
        with torch.no_grad():
            scores = acq(torch.as_tensor(cand, dtype=torch.float64).unsqueeze(1)).numpy()
        x_new = cand[int(np.argmax(scores))]
        r_new = evaluate(x_new)
        X = np.vstack([X, x_new])
        true = np.append(true, r_new)
        y = np.append(y, r_new + exp.noise_std * rng.standard_normal())
    return records
