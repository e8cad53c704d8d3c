"""The paper-protocol variants of the acquisition functions (issue 19): PI/EI with the
literal incumbent (the best rating in D) and σ including β, GP-Hedge updating only the
selected member's gain, and EPD's Monte-Carlo strategy with fresh draws per call."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from arl_wrappers import GPRewardModel
from arl_wrappers.acquisition import EI, EPD, PI, UCB, Hedge, make_acquisition
from arl_wrappers.errors import ConfigurationError


@pytest.fixture()
def model_and_candidates() -> tuple[GPRewardModel, torch.Tensor]:
    rng = np.random.default_rng(7)
    x = rng.uniform(-1, 1, size=(9, 2))
    y = 100 * np.sin(2 * x).sum(1) + rng.normal(0, 5, 9)
    model = GPRewardModel(2)
    model.add(x, y)
    model.set_hyperparameters(lengthscale=[0.7, 1.1], outputscale=2000.0, noise=25.0)
    cand = torch.as_tensor(np.vstack([x, rng.uniform(-1, 1, size=(31, 2))]))
    return model, cand


@pytest.mark.parametrize("noise_in_sigma", [False, True])
def test_pi_and_ei_with_the_literal_incumbent(model_and_candidates, noise_in_sigma) -> None:
    """PI = Φ((μ − max y − ξ s)/σ) and EI = (μ − f* − ξ s)Φ(M) + σφ(M) with f* the best
    rating and σ² = latent variance (+ β), against SciPy on the model's own μ and σ."""
    model, cand = model_and_candidates
    xi = 0.01
    mu, sd = model.predict(cand)
    var = sd.numpy() ** 2 + (model.noise if noise_in_sigma else 0.0)
    sigma = np.sqrt(var)
    best = float(model.train_ratings.max())
    improvement = mu.numpy() - best - xi * model.rating_scale
    z = improvement / sigma
    pi = PI(xi=xi, incumbent="rating", observation_noise=noise_in_sigma).score(model, cand)
    ei = EI(xi=xi, incumbent="rating", observation_noise=noise_in_sigma).score(model, cand)
    np.testing.assert_allclose(pi.numpy(), stats.norm.cdf(z), rtol=1e-9, atol=1e-290)
    np.testing.assert_allclose(
        ei.numpy(),
        improvement * stats.norm.cdf(z) + sigma * stats.norm.pdf(z),
        rtol=1e-9,
        atol=1e-9 * model.rating_scale,
    )
    assert float(pi.max()) > 0.1 and float(ei.max()) > 1.0  # not all in the far tail
    # the best rating is above the best posterior mean here (noisy maximum): the literal
    # incumbent scores every candidate lower than the posterior-mean incumbent
    assert best > float(model.mean(model.train_outcomes).max())
    pi_mean = PI(xi=xi, observation_noise=noise_in_sigma).score(model, cand)
    assert bool((pi <= pi_mean).all()) and bool((pi < pi_mean).any())


def test_literal_incumbent_with_no_rating_is_the_prior_mean() -> None:
    model = GPRewardModel(1)
    cand = torch.linspace(-1, 1, 5, dtype=torch.float64)[:, None]
    a = PI(incumbent="rating").score(model, cand)
    b = PI(incumbent="mean").score(model, cand)
    torch.testing.assert_close(a, b)


def test_hedge_selected_updates_only_the_picked_member(model_and_candidates) -> None:
    """The paper's GP-Hedge: g^j += μ(o^j) for the selected j only; Hoffman et al.'s
    (the default) adds every member's nominee mean."""
    model, cand = model_and_candidates
    for update in ("selected", "all"):
        hedge = Hedge([PI(), EI(), UCB()], eta=1.0, seed=3, update=update)
        picks = set()
        for _ in range(4):
            before = hedge.gains.copy()
            hedge.score(model, cand)
            picks.add(hedge.last_choice)
            nominees = torch.stack(
                [cand[int(m.score(model, cand).argmax())] for m in hedge.portfolio]
            )
            gain = (model.mean(nominees) / model.rating_scale).numpy()
            hedge.after_query(model)
            expected = before + gain
            if update == "selected":
                expected = before.copy()
                expected[hedge.last_choice] += gain[hedge.last_choice]
            np.testing.assert_allclose(hedge.gains, expected, rtol=1e-12)
        changed = np.flatnonzero(hedge.gains).tolist()
        assert changed == ([0, 1, 2] if update == "all" else sorted(picks))
    assert "update='selected'" in repr(Hedge(update="selected"))


def test_epd_mc_fresh_draws(model_and_candidates) -> None:
    """With ``fresh_draws`` each call draws new offsets from one generator seeded once
    (the first call equals the fixed-draw EPD's); without, every call reuses them."""
    model, cand = model_and_candidates
    samples = cand[:20]
    fixed = EPD(strategy="mc", n_samples=6, seed=5)
    fresh = EPD(strategy="mc", n_samples=6, seed=5, fresh_draws=True)
    f1, f2 = (fixed.score(model, cand, samples=samples) for _ in range(2))
    g1, g2 = (fresh.score(model, cand, samples=samples) for _ in range(2))
    torch.testing.assert_close(f1, f2, rtol=0, atol=0)
    torch.testing.assert_close(g1, f1, rtol=0, atol=0)
    assert not torch.allclose(g2, g1)
    # the offsets are the generator's successive standard-normal draws
    gen = torch.Generator().manual_seed(5)
    draws = [torch.randn(6, generator=gen, dtype=torch.float64) for _ in range(3)]
    torch.testing.assert_close(fixed._unit_offsets(torch.float64, torch.device("cpu")), draws[0])
    torch.testing.assert_close(fresh._unit_offsets(torch.float64, torch.device("cpu")), draws[2])


def test_bad_paper_options_are_refused() -> None:
    with pytest.raises(ConfigurationError, match="incumbent"):
        PI(incumbent="best")
    with pytest.raises(ConfigurationError, match="observation_noise"):
        EI(observation_noise=1)
    with pytest.raises(ConfigurationError, match="update"):
        Hedge(update="every")
    with pytest.raises(ConfigurationError, match="fresh_draws"):
        EPD(strategy="mc", fresh_draws="yes")
    pi = make_acquisition("pi", incumbent="rating", observation_noise=True)
    assert repr(pi) == "PI(xi=0.01, threshold=1.1, incumbent='rating', observation_noise=True)"
    assert math.isfinite(pi.xi)


def test_hedge_portfolio_from_names_and_pairs(model_and_candidates) -> None:
    """Members given as names or (name, kwargs) pairs are the acquisitions
    ``make_acquisition`` builds: same scores as the objects."""
    model, cand = model_and_candidates
    paper = {"xi": 0.01, "incumbent": "rating", "observation_noise": True}
    hedge = Hedge([("pi", paper), ("ei", paper), "ucb"], seed=0, update="selected")
    objects = [PI(**paper), EI(**paper), UCB()]
    for member, obj in zip(hedge.portfolio, objects, strict=True):
        assert repr(member) == repr(obj)
        torch.testing.assert_close(member.score(model, cand), obj.score(model, cand))
    with pytest.raises(ConfigurationError, match="acquisition"):
        Hedge(["pi", "nope"])


def test_summaries_use_the_sample_std() -> None:
    """Tables and figures report the sample std (ddof = 1) over seeds, as
    ``statistics.stdev``; one seed has no spread (0)."""
    import statistics

    from arl_wrappers.experiments.runner import _mean_std
    from arl_wrappers.plots import mean_std_curve, sample_std

    values = [989.2, 961.0, 1000.0, 975.5]
    assert _mean_std(values)["std"] == pytest.approx(statistics.stdev(values), rel=1e-12)
    assert _mean_std([5.0]) == {"mean": 5.0, "std": 0.0, "n": 1}
    runs = [[{"episodes": 50, "r": a}, {"episodes": 100, "r": b}] for a, b in [(1, 4), (3, 8)]]
    _, mean, std = mean_std_curve(runs, "r")
    np.testing.assert_allclose(mean, [2.0, 6.0])
    np.testing.assert_allclose(std, [statistics.stdev([1, 3]), statistics.stdev([4, 8])])
    np.testing.assert_array_equal(sample_std(np.ones((1, 3)), axis=0), np.zeros(3))


def test_table2_squared_reading_reward() -> None:
    """The squared reading of the 1-VP reward: 1000 − 100‖o‖² for the via-point offset
    o (the task's own reward is the cone 1000 − 100‖o‖)."""
    from arl_wrappers.experiments.paper import get_experiment
    from arl_wrappers.experiments.runner import TASKS

    offsets = np.array([[0.0, 0.0], [0.3, -0.4], [1.0, 2.0]])
    squared = TASKS["via1_squared"].true_reward({"outcomes": offsets})
    np.testing.assert_allclose(squared, [1000.0, 975.0, 500.0], rtol=1e-12)
    cone = TASKS["via1"].true_reward({"outcomes": offsets})
    np.testing.assert_allclose(cone, [1000.0, 950.0, 1000.0 - 100.0 * math.sqrt(5.0)])
    assert get_experiment("table2_cone5").noise_std == 5.0
    assert get_experiment("table2_squared").task == "via1_squared"


def test_table2_feature_task_gives_irl_features_and_the_cone_reward() -> None:
    """via1_features: the GP sees MaxEnt IRL's features [|o|, o²] of the via-point
    offset o, and the programmed expert still scores the cone 1000 − 100‖o‖."""
    from arl_wrappers.experiments.irl import outcome_features
    from arl_wrappers.experiments.runner import TASKS

    task = TASKS["via1_features"]
    env, raw_env = task.make_env(), TASKS["via1"].make_env()
    omegas = np.random.default_rng(0).normal(scale=0.5, size=(6, env.action_space.shape[0]))
    out, raw = env.rollout_batch(omegas), raw_env.rollout_batch(omegas)
    o = raw["outcomes"]
    np.testing.assert_array_equal(out["outcomes"], np.concatenate([np.abs(o), o**2], axis=1))
    np.testing.assert_array_equal(out["outcomes"], outcome_features(o))
    assert task.outcome_dim == out["outcomes"].shape[1] == 4
    np.testing.assert_allclose(
        task.true_reward(out), 1000.0 - 100.0 * np.linalg.norm(o, axis=1), rtol=1e-12
    )
    np.testing.assert_array_equal(out["rewards"], raw["rewards"])


def test_summary_reports_the_best_rollout() -> None:
    """best_rollout_true_reward: per run the best single rollout over its iterations,
    then mean ± sample std over seeds (beside the best policy mean)."""
    from arl_wrappers.experiments.paper import get_experiment
    from arl_wrappers.experiments.runner import RunResult, summarize

    exp = get_experiment("table2_kernels")

    def run(seed: int, best: list[float], mean: list[float]) -> RunResult:
        recs = [
            {"method": "A", "seed": seed, "true_reward": m, "best_sample_true_reward": b}
            for b, m in zip(best, mean, strict=True)
        ]
        return RunResult("A", seed, recs, 1.0)

    out = summarize(
        exp, [run(0, [990.0, 996.0], [950.0, 980.0]), run(1, [999.0, 985.0], [960.0, 970.0])]
    )
    assert out["A"]["best_rollout_true_reward"]["mean"] == pytest.approx(997.5)
    assert out["A"]["best_rollout_true_reward"]["std"] == pytest.approx(math.sqrt(4.5))
    assert out["A"]["best_true_reward"]["mean"] == pytest.approx(975.0)
    legacy = summarize(
        exp, [RunResult("B", 0, [{"method": "B", "seed": 0, "true_reward": 1.0}], 1.0)]
    )
    assert "best_rollout_true_reward" not in legacy["B"]


def test_literal_pi_variants_exclude_rated_nominees() -> None:
    """fig10_literal / fig8_literal: the paper's PI (literal incumbent, σ with β,
    ξ = 0.01) with sparse sampling off, so a rated nominee is passed over."""
    from arl_wrappers.experiments.paper import PI_PAPER, get_experiment

    for name in ("fig10_literal", "fig8_literal"):
        pis = [
            m for m in get_experiment(name).methods if m.acquisition == "pi" and m.learner != "bo"
        ]
        assert pis and all(
            not m.sparse and dict(m.params) == {"threshold": 1.1, **PI_PAPER} for m in pis
        )


def test_the_rating_incumbent_takes_out_each_raters_offset_and_scale():
    # the best raw rating of a rater with an offset of +3 was f(o*): PI scored ~0 everywhere
    from arl_wrappers.acquisition import EI, PI
    from arl_wrappers.reward_model import GPRewardModel

    rng = np.random.default_rng(4)
    xa, xb = rng.uniform(-2, 2, size=(2, 8, 1))
    ya = np.sin(2 * xa[:, 0]) + 0.05 * rng.normal(size=8)
    yb = 2.0 * np.sin(2 * xb[:, 0]) + 3.0 + 0.05 * rng.normal(size=8)
    model = GPRewardModel(1, seed=0)
    model.add(xa, ya, raters="A")
    model.add(xb, yb, raters="B")
    model.fit()
    p = model.rater_parameters()["B"]
    m = model.prior_mean  # the likelihood: y − m = s_r (f − m) + o_r (rating units)
    ref = np.concatenate([ya, m + (yb - m - p["offset"]) / p["scale"]])
    np.testing.assert_allclose(model.reference_ratings().numpy(), ref, rtol=1e-9, atol=1e-9)
    assert abs(p["scale"] - 2.0) < 0.5
    candidates = np.linspace(-2, 2, 9)[:, None]
    mu, sd = model.predict(candidates)
    best = float(ref.max())
    xi = 0.01 * model.rating_scale
    from scipy import stats

    expected = stats.norm.cdf((mu.numpy() - best - xi) / np.maximum(sd.numpy(), 1e-12))
    got = PI(xi=0.01, incumbent="rating").score(model, candidates).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-9)
    assert got.max() > 0.5  # before: about 1e-55 at best
    assert EI(incumbent="rating").score(model, candidates).numpy().max() > 0.01
    one = GPRewardModel(1, seed=0)
    one.add(xa, ya)
    assert torch.equal(one.reference_ratings(), one.train_ratings)  # one rater: the ratings
