"""The models under the caller's torch modes and with unusual inputs: fits inside
``torch.no_grad()`` / ``torch.inference_mode()``, kept scratch buffers across inference
mode, a failed fit leaving the model as it was, Hedge's default seed, state dicts and
posteriors that do not share memory with the model or the caller, read-only NumPy
inputs and bfloat16 tensors."""

from __future__ import annotations

import types
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch

import arl_wrappers as arl
from arl_wrappers import _parallel
from arl_wrappers.acquisition import EPD, UCB, Hedge
from arl_wrappers.errors import NotFittedError

pytestmark = pytest.mark.usefixtures("one_thread")

_RNG = np.random.default_rng(0)
X = _RNG.normal(size=(16, 2))
Y = np.sin(2.0 * X[:, 0]) + X[:, 1]
Q = _RNG.normal(size=(5, 2))
EPISODES = [_RNG.normal(size=(int(_RNG.integers(2, 5)), 2)) for _ in range(10)]
EP_RATINGS = [float(e[:, 0].sum()) for e in EPISODES]

_MODES: dict[str, Callable[[], Any]] = {
    "grad": torch.enable_grad,
    "no_grad": torch.no_grad,
    "inference_mode": torch.inference_mode,
}


def _build(kind: str) -> arl.GPRewardModel:
    if kind == "step":
        return arl.StepRewardModel(seed=0, n_restarts=2, max_iter=60)
    return arl.GPRewardModel(2, seed=0, n_restarts=2, max_iter=60)


def _add(model: arl.GPRewardModel, kind: str) -> None:
    """``(16, 2)`` outcomes rated by one rater / two raters, ratings and comparisons,
    or 10 episodes of a step model."""
    if kind == "one rater":
        model.add(X, Y)
    elif kind == "two raters":
        model.add(X, Y, raters=["a", "b"] * 8)
    elif kind == "comparisons":
        model.add(X[:6], Y[:6])
        model.add_comparisons(X[6:11], X[11:16], (Y[6:11] > Y[11:16]).astype(float))
    else:
        model.add(EPISODES, EP_RATINGS)


def _fitted(model: arl.GPRewardModel, kind: str) -> list[np.ndarray]:
    """What a fit decides: hyper-parameters, predictions (and raters' parameters)."""
    query = EPISODES[:3] if kind == "step" else Q
    mean, std = model.predict(query)
    out = [
        model.lengthscale.numpy(),
        np.array([model.outputscale, model.noise]),
        mean.numpy(),
        std.numpy(),
    ]
    for values in model.rater_parameters().values():
        out.append(np.array(list(values.values()), dtype=float))
    return out


def _assert_same(a: list[np.ndarray], b: list[np.ndarray]) -> None:
    assert len(a) == len(b)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)  # bit for bit


def _reference(kind: str) -> list[np.ndarray]:
    model = _build(kind)
    _add(model, kind)
    model.fit()
    return _fitted(model, kind)


KINDS = ["one rater", "two raters", "comparisons", "step"]


# ----------------------------------------------------- 1. fit under no_grad / inference
@pytest.mark.parametrize("kind", KINDS)
def test_fit_under_no_grad_and_inference_mode_equals_the_fit_with_grad(kind: str) -> None:
    ref = _reference(kind)
    for mode in ("no_grad", "inference_mode"):
        model = _build(kind)
        _add(model, kind)
        with _MODES[mode]():
            out = model.fit()
        assert np.isfinite(out["mll"])
        _assert_same(_fitted(model, kind), ref)
        assert torch.is_grad_enabled()  # the caller's mode is back afterwards


@pytest.mark.parametrize("kind", ["one rater", "comparisons", "step"])
@pytest.mark.parametrize(
    ("build", "add", "fit"),
    [
        ("grad", "inference_mode", "inference_mode"),
        ("inference_mode", "inference_mode", "inference_mode"),
        ("grad", "inference_mode", "grad"),
    ],
)
def test_fit_with_answers_added_in_inference_mode(
    kind: str, build: str, add: str, fit: str
) -> None:
    """Tensors made inside inference mode (the answers, or the whole model) cannot take
    part in autograd: the fit works on normal copies, with the same result."""
    ref = _reference(kind)
    with _MODES[build]():
        model = _build(kind)
    with _MODES[add]():
        _add(model, kind)
    with _MODES[fit]():
        model.fit()
    _assert_same(_fitted(model, kind), ref)
    if kind == "step":
        model.add(EPISODES[:2], EP_RATINGS[:2])
    else:
        model.add(X[:2], Y[:2])
    model.fit()  # later work outside inference mode goes on
    assert np.isfinite(model.noise)


def test_learner_update_inside_no_grad_refits_as_outside() -> None:
    """An RL loop that steps its envs under ``torch.no_grad()`` runs the learner there."""

    def run(mode: str) -> np.ndarray:
        oracle = arl.NoisyOracle(lambda ep: float(np.sin(2.0 * ep.outcome[0])), 0.1, seed=0)
        model = arl.GPRewardModel(2, seed=0, n_restarts=2, max_iter=60)
        learner = arl.ActiveRewardLearner(model, oracle, acquisition=UCB())
        episodes = [arl.Episode(outcome=x, episode_id=f"e{i}") for i, x in enumerate(X[:8])]
        with _MODES[mode]():
            learner.update(episodes)
        assert learner.total_queries > 0
        return learner.reward(Q).numpy()

    np.testing.assert_array_equal(run("no_grad"), run("grad"))


def _state_values(model: arl.GPRewardModel) -> dict[str, Any]:
    def plain(v: Any) -> Any:
        if isinstance(v, torch.Tensor):
            return v.numpy().tolist()
        if isinstance(v, dict):
            return {k: plain(w) for k, w in v.items()}
        if isinstance(v, list | tuple):
            return [plain(w) for w in v]
        return v

    return plain(model.state_dict())


@pytest.mark.parametrize("kind", KINDS)
def test_a_fit_whose_restarts_all_fail_leaves_the_model_as_it_was(
    kind: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = _build(kind)
    _add(model, kind)
    model.fit()
    if kind == "step":
        model.add(EPISODES[:3], [1.0, -1.0, 2.0])
    else:
        model.add(
            Q[:3], [1.0, -1.0, 2.0], **({"raters": ["b"] * 3} if kind == "two raters" else {})
        )
    before, state = _fitted(model, kind), _state_values(model)

    def fails(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError("numerical failure")

    def never_finite(fun: Any, x0: np.ndarray, **kwargs: Any) -> types.SimpleNamespace:
        return types.SimpleNamespace(fun=float("inf"), x=x0)

    monkeypatch.setattr("botorch.optim.fit.fit_gpytorch_mll_scipy", fails)
    monkeypatch.setattr("scipy.optimize.minimize", never_finite)
    with pytest.raises(NotFittedError, match="every L-BFGS restart failed"):
        model.fit()
    _assert_same(_fitted(model, kind), before)
    assert _state_values(model) == state
    monkeypatch.undo()
    model.fit()  # and it fits as before
    assert np.isfinite(model.noise)


# ------------------------------------------------ 2. scratch buffers and inference mode
def test_scratch_tensor_made_in_inference_mode_is_made_anew_outside() -> None:
    scratch: dict[str, Any] = {}
    with torch.inference_mode():
        inner = _parallel.scratch_tensor(scratch, "k", 8, torch.float64, torch.device("cpu"))
    assert inner.is_inference()
    outer = _parallel.scratch_tensor(scratch, "k", 4, torch.float64, torch.device("cpu"))
    assert not outer.is_inference() and outer is not inner
    outer.fill_(1.0)  # writable outside
    with torch.inference_mode():  # a normal buffer serves inside too
        again = _parallel.scratch_tensor(scratch, "k", 4, torch.float64, torch.device("cpu"))
        again.fill_(2.0)
    assert again is outer and float(outer.sum()) == 8.0


def test_thread_scratch_drops_inference_entries_outside_inference_mode() -> None:
    with torch.inference_mode():
        own = _parallel.thread_scratch()
        own["test_list"] = [torch.zeros(3), torch.zeros(3)]
        own["test_tensor"] = torch.zeros(3)
    own["test_normal"] = torch.zeros(3)
    own = _parallel.thread_scratch()
    assert "test_list" not in own and "test_tensor" not in own
    assert "test_normal" in own
    del own["test_normal"]


def _epd_model() -> tuple[arl.GPRewardModel, torch.Tensor]:
    model = arl.GPRewardModel(2, seed=0)
    model.set_hyperparameters(lengthscale=[1.0, 1.5], outputscale=2.0, noise=0.05)
    model.add(X, Y)
    return model, torch.tensor(_RNG.normal(size=(40, 2)))


@pytest.mark.parametrize("threads", [1, 2])
def test_epd_inside_inference_mode_leaves_later_epd_calls_working(threads: int) -> None:
    model, cand = _epd_model()
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        small = EPD().score(model, cand[:8], samples=cand[:8])
        with torch.inference_mode():  # more candidates: the kept buffers grow in there
            inside = EPD().score(model, cand, samples=cand)
        outside = EPD().score(model, cand, samples=cand)
        again = EPD().score(model, cand[:8], samples=cand[:8])
    finally:
        torch.set_num_threads(old)
    assert torch.equal(outside, inside.clone())
    assert torch.equal(again, small)


# ----------------------------------------------------------------- 3. Hedge's seed
def test_hedge_default_seed_is_zero_as_for_random_and_epd() -> None:
    model, cand = _epd_model()

    def choices(hedge: Hedge) -> list[int]:
        out = []
        for _ in range(16):
            hedge.score(model, cand[:10])
            assert hedge.last_choice is not None
            out.append(hedge.last_choice)
        return out

    default = choices(Hedge())
    assert default == choices(Hedge()) == choices(Hedge(seed=0))
    assert len(set(default)) > 1  # real draws, not a constant


# ------------------------------------------------------------ 4. no shared memory
def test_editing_a_state_dict_leaves_the_model_unchanged() -> None:
    model = arl.GPRewardModel(2, seed=0, n_restarts=2, max_iter=60)
    model.add(X[:10], Y[:10], raters=["a", "b"] * 5)
    model.add_comparisons(X[10:13], X[13:16], [1.0, 0.0, 0.5])
    model.fit()
    before = model.predict(Q)
    state = model.state_dict()
    for key in ("train_x", "train_y", "x_shift", "x_scale", "stats_mean", "stats_m2"):
        state[key].mul_(3.0).add_(1.0)
    answers = state["answers"]
    for key in ("labels", "rater_noise", "rater_offset", "rater_scale", "rater_cnoise"):
        answers[key].mul_(0.5).add_(0.25)
    answers["comp_a"]["features"].mul_(3.0)
    answers["comp_b"]["features"].mul_(3.0)
    answers["rating_raters"].zero_()
    after = model.predict(Q)
    assert torch.equal(after[0], before[0]) and torch.equal(after[1], before[1])
    np.testing.assert_array_equal(model.train_ratings.numpy(), Y[:10])


def test_a_model_loaded_from_a_state_dict_does_not_share_it() -> None:
    model = arl.GPRewardModel(2, seed=0, n_restarts=2, max_iter=60)
    model.add(X, Y)
    model.fit()
    state = model.state_dict()
    other = arl.GPRewardModel(2)
    other.load_state_dict(state)
    before = other.predict(Q)
    state["train_y"].mul_(100.0)
    state["x_scale"].fill_(1.0)
    after = other.predict(Q)
    assert torch.equal(after[0], before[0]) and torch.equal(after[1], before[1])


def test_editing_a_step_model_state_dict_leaves_the_model_unchanged() -> None:
    model = arl.StepRewardModel(seed=0, n_restarts=2, max_iter=60)
    model.add(EPISODES, EP_RATINGS)
    model.fit()
    before = model.predict(EPISODES[:3])
    state = model.state_dict()
    state["train_x"].mul_(3.0)
    state["train_y"].mul_(3.0)
    state["x_scale"].fill_(7.0)
    state["step"]["lengths"].fill_(1)
    state["step"]["reservoir"].mul_(3.0)
    after = model.predict(EPISODES[:3])
    assert torch.equal(after[0], before[0]) and torch.equal(after[1], before[1])
    assert torch.equal(model.train_outcomes.lengths, torch.tensor([len(e) for e in EPISODES]))


def test_posterior_outcomes_are_not_the_callers_array() -> None:
    model = arl.GPRewardModel(2, seed=0)
    model.add(X, Y)
    for query in (Q.copy(), torch.tensor(Q)):
        post = model.posterior(query)
        post.outcomes[0, 0] = 123.0
        np.testing.assert_array_equal(np.asarray(query), Q)


# ------------------------------------------------------------- 5. read-only inputs
def _read_only_forms(tmp_path: Any) -> dict[str, np.ndarray]:
    frombuffer = np.frombuffer(X.tobytes(), dtype=np.float64).reshape(X.shape)
    path = tmp_path / "x.dat"
    X.tofile(path)
    memmap = np.memmap(path, dtype=np.float64, mode="r", shape=X.shape)
    flagged = X.copy()
    flagged.flags.writeable = False
    return {"frombuffer": frombuffer, "memmap": memmap, "flag": flagged}


def test_read_only_inputs_give_no_warning_and_the_same_posterior(tmp_path: Any) -> None:
    ref = arl.GPRewardModel(2, seed=0)
    ref.set_hyperparameters(lengthscale=1.0, outputscale=2.0, noise=0.1)
    ref.add(X, Y)
    want = ref.predict(X[:4])
    ratings = Y.copy()
    ratings.flags.writeable = False
    for name, outcomes in _read_only_forms(tmp_path).items():
        assert not outcomes.flags.writeable, name
        model = arl.GPRewardModel(2, seed=0)
        model.set_hyperparameters(lengthscale=1.0, outputscale=2.0, noise=0.1)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            model.add(outcomes, ratings)
            got = model.predict(outcomes[:4])
            post = model.posterior(outcomes[:4])
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]), name
        post.outcomes.fill_(0.0)  # its own copy, writable
        np.testing.assert_array_equal(outcomes[:4], X[:4])


def test_read_only_episodes_give_no_warning() -> None:
    episodes = []
    for e in EPISODES:
        e = e.copy()
        e.flags.writeable = False
        episodes.append(e)
    model = arl.StepRewardModel(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.add(episodes, EP_RATINGS)
    np.testing.assert_array_equal(model.train_outcomes.features.numpy(), np.concatenate(EPISODES))


# ------------------------------------------------------------------- 6. bfloat16
def test_bfloat16_ratings_labels_outcomes_and_episodes_are_read_as_float64() -> None:
    values = torch.tensor([0.5, -1.25, 2.0, 0.75, 3.5, -0.125], dtype=torch.float64)
    outcomes = torch.tensor(X[:6])
    model = arl.GPRewardModel(2, seed=0)
    model.add(outcomes, values.bfloat16())
    assert torch.equal(model.train_ratings, values)
    model.add_comparisons(X[6:8], X[8:10], torch.tensor([1.0, 0.5]).bfloat16())
    assert torch.equal(model.train_comparisons[2], torch.tensor([1.0, 0.5], dtype=torch.float64))
    one = torch.tensor([0.5, -0.25], dtype=torch.float64)
    mean16, std16 = model.predict(one.bfloat16())
    mean64, std64 = model.predict(one)
    assert torch.equal(mean16, mean64) and torch.equal(std16, std64)

    step = arl.StepRewardModel(seed=0)
    episode = torch.tensor([[0.5, 1.0], [-2.0, 0.25]], dtype=torch.float64)
    step.add([episode.bfloat16()], torch.tensor([1.5]).bfloat16())
    step.add(episode.bfloat16()[None], [2.0])  # an (N, T, p) tensor
    assert torch.equal(step.train_outcomes.features, torch.cat([episode, episode]))
    assert torch.equal(step.train_ratings, torch.tensor([1.5, 2.0], dtype=torch.float64))
