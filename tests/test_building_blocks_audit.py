"""Audit of the building blocks: outcome functions, episode records, oracles, args.

Each test pins one fixed defect (it failed before the fix) with real values.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from arl_wrappers import ActiveRewardLearner, Episode, GPRewardModel, Trajectory
from arl_wrappers._validation import DECIMAL_TEXT, check_name, parse_decimal
from arl_wrappers.args import parse_args
from arl_wrappers.comparison_oracle import PreferenceTeacher, bpref_teacher
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.oracle import (
    ConsoleOracle,
    MyopicRater,
    NoisyOracle,
    RaterPanel,
    SimulatedRater,
)
from arl_wrappers.outcomes import (
    Concat,
    EpisodeLength,
    FinalObservation,
    InfoStatistic,
    ObservationStatistic,
    compute_outcome,
    outcome_dim,
)
from arl_wrappers.store import RatingStore
from arl_wrappers.ui._queries import parse_rating


def _traj(obs: np.ndarray) -> Trajectory:
    return Trajectory(observations=[np.zeros_like(obs), obs], actions=[0], rewards=[0.0])


# ------------------------------------------------- 1. dims without the observation space
@pytest.mark.parametrize(
    ("index", "obs_shape", "length", "flat_dim"),
    [
        (0, (4, 3), 3, 1),  # a row of a (4, 3) observation; 1 on a flat one
        ([0, 2], (4, 3), 6, 2),  # two rows
        (slice(0, 2), (4, 3), 6, 2),
        (slice(None, 3, -1), (10,), 6, None),  # was dim 0
        (slice(8, 10), (9,), 1, 2),  # a flat observation shorter than the stop
        (np.array([1, 3]), (5,), 2, 2),
    ],
)
def test_index_dim_on_a_flat_observation_exact_with_the_space(
    index: Any, obs_shape: tuple[int, ...], length: int, flat_dim: int | None
) -> None:
    fn = FinalObservation(index=index)
    obs = np.arange(float(np.prod(obs_shape))).reshape(obs_shape)
    assert fn(_traj(obs)).shape == (length,)
    assert fn.dim == flat_dim and outcome_dim(fn) == flat_dim
    assert outcome_dim(fn, gym.spaces.Box(-100, 100, obs_shape)) == length


def test_concat_dim_follows_its_parts() -> None:
    img = np.arange(60.0).reshape(4, 5, 3)
    c = Concat(FinalObservation(index=0), EpisodeLength())
    assert c.dim == 2  # on a flat observation
    assert outcome_dim(c, gym.spaces.Box(0, 255, (4, 5, 3))) == 16
    assert compute_outcome(c, _traj(img), 16).shape == (16,)
    assert Concat(FinalObservation(), EpisodeLength()).dim is None


def test_torchrl_transform_accepts_a_row_of_a_matrix_observation() -> None:
    pytest.importorskip("torchrl")
    from arl_wrappers.torchrl import ActiveRewardTransform

    learner = ActiveRewardLearner(
        GPRewardModel(outcome_dim=3), NoisyOracle(lambda e: 0.0, 1.0, seed=0)
    )
    transform = ActiveRewardTransform(FinalObservation(index=0), learner=learner)
    assert transform._dim == 3  # from the learner's model; was a ShapeError (1 vs 3)
    import torch
    from torchrl.data import Composite, Unbounded

    spec = Composite(observation=Unbounded(shape=(4, 3), dtype=torch.float64))
    assert transform._resolve_dim(spec) == 3  # checked against the spec: a row of 3
    wrong = ActiveRewardLearner(
        GPRewardModel(outcome_dim=2), NoisyOracle(lambda e: 0.0, 1.0, seed=0)
    )
    with pytest.raises(ShapeError, match="^outcome_dim: 2 but the outcome function gives 3"):
        ActiveRewardTransform(FinalObservation(index=0), learner=wrong)._resolve_dim(spec)


def test_gymnasium_wrapper_resolves_the_dim_from_the_space() -> None:
    from arl_wrappers.wrappers import OutcomeWrapper

    class MatrixObs(gym.Env):
        observation_space = gym.spaces.Box(-10, 10, (4, 3))
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed: Any = None, options: Any = None) -> Any:
            super().reset(seed=seed)
            return np.zeros((4, 3), np.float32), {}

        def step(self, action: Any) -> Any:
            return np.arange(12, dtype=np.float32).reshape(4, 3), 0.0, True, False, {}

    env = OutcomeWrapper(MatrixObs(), FinalObservation(index=1))
    env.reset(seed=0)
    *_, info = env.step(0)
    assert info[env.info_key].outcome.tolist() == [3.0, 4.0, 5.0]


# --------------------------------------------------------------------- 2. index entries
@pytest.mark.parametrize(
    "index",
    [
        np.array([True, False, True]),
        [True, False],
        [0.9, 2.2],
        np.array([0.0, 1.0]),
        True,
        1.0,
        [[0, 1]],
        "0",
        slice(0, 3, 0),
        slice(0.5, 2),
    ],
)
def test_index_refuses_bools_floats_and_zero_step(index: Any) -> None:
    with pytest.raises(ConfigurationError, match="^index: "):
        FinalObservation(index=index)


def test_valid_indexes_keep_numpy_values() -> None:
    obs = np.array([10.0, 20.0, 30.0])
    assert FinalObservation(index=np.array([2, 0]))(_traj(obs)).tolist() == [30.0, 10.0]
    assert FinalObservation(index=np.int64(1))(_traj(obs)).tolist() == [20.0]
    assert FinalObservation(index=slice(None, None, -1))(_traj(obs)).tolist() == [30.0, 20.0, 10.0]
    assert FinalObservation(index=np.flatnonzero([True, False, True]))(_traj(obs)).tolist() == [
        10.0,
        30.0,
    ]


# ---------------------------------------------------------------------- 3. no aliasing
def test_episode_outcome_is_a_copy_of_the_callers_array() -> None:
    buf = np.zeros(2)
    episodes = []
    for k in range(3):
        buf[:] = [k, k]
        episodes.append(Episode(outcome=buf))
    assert [e.outcome.tolist() for e in episodes] == [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]


@pytest.mark.parametrize("statistic", ["final", "initial"])
def test_observation_statistic_returns_a_copy(statistic: str) -> None:
    last = np.array([1.0, 2.0, 3.0])
    first = np.array([4.0, 5.0, 6.0])
    traj = Trajectory(observations=[first, last], actions=[0], rewards=[0.0])
    out = ObservationStatistic(statistic=statistic)(traj)
    out -= 10.0
    assert last.tolist() == [1.0, 2.0, 3.0] and first.tolist() == [4.0, 5.0, 6.0]
    ep = Episode(
        outcome=compute_outcome(FinalObservation(index=slice(0, 2)), traj), trajectory=traj
    )
    ep.outcome *= 0.0
    assert traj.observations[-1].tolist() == [1.0, 2.0, 3.0]


# ------------------------------------------------------------- 4. console rating text
@pytest.mark.parametrize("text", ["5_0", "1e2", "\uff15", " 1_000 ", "0x5", "inf", "nan"])
def test_console_refuses_what_the_web_page_refuses(text: str) -> None:
    answers = iter([text, "7.5"])
    printed: list[str] = []
    oracle = ConsoleOracle(
        rating_range=(-1000, 1000), input_fn=lambda p: next(answers), print_fn=printed.append
    )
    assert oracle.rate(Episode(outcome=[0.0])) == 7.5  # the second answer
    assert repr(text.strip()) in printed[1]
    assert parse_rating(text, (-1000, 1000))[0] is None


@pytest.mark.parametrize(("text", "value"), [(" 7 ", 7.0), ("-0.5", -0.5), ("+3.", 3.0)])
def test_console_and_page_accept_the_same_decimals(text: str, value: float) -> None:
    oracle = ConsoleOracle(input_fn=lambda p: text, print_fn=lambda t: None)
    assert oracle.rate(Episode(outcome=[0.0])) == value
    assert parse_rating(text, (-1000, 1000)) == (value, None)
    assert parse_decimal(text) == value and DECIMAL_TEXT.fullmatch(text.strip())


def test_console_keeps_its_messages() -> None:
    answers = iter(["abc", "nan", "1e2", "2"])
    printed: list[str] = []
    oracle = ConsoleOracle(input_fn=lambda p: next(answers), print_fn=printed.append)
    assert oracle.rate(Episode(outcome=[0.0])) == 2.0
    assert "'abc' is not a number" in printed[1]
    assert "'nan' is not a finite number" in printed[2]
    assert "'1e2' is not a number" in printed[3]


# --------------------------------------------------------------- 5. RaterPanel hooks
class _Attaching(NoisyOracle):
    attached: Any = None

    def attach(self, learner: Any) -> None:
        self.attached = learner


def test_panel_passes_attach_on_to_its_raters() -> None:
    a = _Attaching(lambda e: 0.0, 1.0, seed=0, name="a")
    b = _Attaching(lambda e: 0.0, 1.0, seed=1, name="b")
    panel = RaterPanel([a, b])
    learner = ActiveRewardLearner(GPRewardModel(outcome_dim=1), panel)
    assert a.attached is learner and b.attached is learner
    assert panel.store is None and not panel.stores_ratings and not panel.stores_comparisons


def test_panel_stores_each_answer_once(tmp_path: Path) -> None:
    store = RatingStore(tmp_path / "p.db", run_id="p", outcome_dim=1)
    panel = RaterPanel(
        [NoisyOracle(lambda e: 1.0, 0.0, name="a"), NoisyOracle(lambda e: 2.0, 0.0, name="b")]
    )
    learner = ActiveRewardLearner(GPRewardModel(outcome_dim=1), panel, store=store)
    learner.update([Episode(outcome=[0.0]), Episode(outcome=[1.0])])
    learner.update([Episode(outcome=[0.5]), Episode(outcome=[1.5])])
    n = learner.total_queries
    records = store.records()
    assert n >= 2 and len(records) == n  # one stored record per answer
    assert sorted({r.rater for r in records}) == ["a", "b"]
    store.close()


def test_panel_refuses_raters_that_store_their_own_answers(tmp_path: Path) -> None:
    from arl_wrappers.ui import WebOracle

    store = RatingStore(tmp_path / "w.db", run_id="w", outcome_dim=1, rating_range=(0, 10))
    web = WebOracle(store, rating_range=(0, 10), print_fn=None, media_dir=tmp_path / "m")
    with pytest.raises(ConfigurationError, match="^raters: 'web' stores its own answers"):
        RaterPanel([web, NoisyOracle(lambda e: 1.0, 0.0, name="b")])
    # a WebOracle without a store adopts the learner's when attached: refused then
    bare = WebOracle(rating_range=(0, 10), print_fn=None, media_dir=tmp_path / "m2")
    panel = RaterPanel([bare, NoisyOracle(lambda e: 1.0, 0.0, name="b")])
    with pytest.raises(ConfigurationError, match="^raters: 'web' stores its own answers"):
        ActiveRewardLearner(GPRewardModel(outcome_dim=1), panel, store=store)
    # ... and accepted (attached) with a learner that has no store: nothing stores twice
    bare2 = WebOracle(rating_range=(0, 10), print_fn=None, media_dir=tmp_path / "m3")
    learner = ActiveRewardLearner(
        GPRewardModel(outcome_dim=1), RaterPanel([bare2, NoisyOracle(lambda e: 1.0, name="b")])
    )
    assert bare2._learner is learner and not bare2.stores_ratings
    for o in (web, bare, bare2):
        o.close()
    store.close()


def test_a_learner_refused_by_its_oracles_attach_closes_the_store_it_opened(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from arl_wrappers.ui import WebOracle

    closed: list[Path] = []
    original = RatingStore.close

    def close(self: RatingStore) -> None:
        closed.append(Path(self.path))
        original(self)

    monkeypatch.setattr(RatingStore, "close", close)
    web = WebOracle(rating_range=(0, 10), print_fn=None, media_dir=tmp_path / "m")
    panel = RaterPanel([web, NoisyOracle(lambda e: 1.0, 0.0, name="b")])
    with pytest.raises(ConfigurationError, match="^raters: 'web' stores its own answers"):
        ActiveRewardLearner(GPRewardModel(outcome_dim=1), panel, store=tmp_path / "opened.db")
    assert closed == [tmp_path / "opened.db"]
    web.close()


# --------------------------------------------------------- 6. myopic scalar step rewards
def test_myopic_refuses_a_scalar_step_reward_fn() -> None:
    ep = Episode(outcome=[4.0])
    with pytest.raises(ShapeError, match="^step_reward_fn: expected \\(T,\\) per-step"):
        MyopicRater(lambda e: float(e.outcome[0]), gamma=0.5).rate(ep)
    teacher = bpref_teacher("myopic", step_reward_fn=lambda e: np.float64(e.outcome[0]))
    with pytest.raises(ShapeError, match="^step_reward_fn: "):
        teacher.compare(ep, Episode(outcome=[3.0]))
    # per-step rewards still rate as before: 0.25*1 + 0.5*2 + 1*4
    assert MyopicRater(lambda e: [1.0, 2.0, 4.0], gamma=0.5).rate(ep) == 5.25
    assert MyopicRater(lambda e: [3.0], gamma=0.5).rate(ep) == 3.0  # a 1-step list is fine


# ------------------------------------------------------------------------ 7. args.py
@dataclasses.dataclass
class _Args:
    """Demo arguments."""

    render: bool = False
    """render the episodes"""
    device: str | None = None
    """torch device, None: auto"""
    n: int | None = None
    lr: float = 1
    seed: int = 0
    sizes: tuple = (64, 64)


@pytest.mark.parametrize(
    ("text", "value"),
    [("true", True), ("YES", True), ("On", True), ("1", True), ("0", False), ("off", False)],
)
def test_bool_flag_accepts_the_usual_words(text: str, value: bool) -> None:
    assert parse_args(_Args, ["--render", text]).render is value


@pytest.mark.parametrize("text", ["ture", "2", "", "y"])
def test_bool_flag_refuses_other_text(text: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        parse_args(_Args, ["--render", text])
    assert exc.value.code == 2
    assert "argument --render: invalid boolean value" in capsys.readouterr().err


def test_none_default_and_float_fields_parse_from_the_annotation() -> None:
    args = parse_args(_Args, ["--device", "cuda", "--n", "3", "--lr", "0.5"])
    assert (args.device, args.n, args.lr) == ("cuda", 3, 0.5)
    assert isinstance(args.n, int)
    assert parse_args(_Args, []) == _Args(sizes=[64, 64])  # type: ignore[arg-type]
    assert parse_args(_Args, ["--seed", "7"]).seed == 7


# ---------------------------------------------------------------------- 8. minor ones
@pytest.mark.parametrize("bad", [5, ["a"], ""])
def test_rater_names_are_checked(bad: Any) -> None:
    for make in (
        lambda: NoisyOracle(lambda e: 0.0, 1.0, name=bad),
        lambda: SimulatedRater(lambda e: 0.0, name=bad),
        lambda: MyopicRater(name=bad),
        lambda: ConsoleOracle(name=bad),
        lambda: PreferenceTeacher(lambda e: 0.0, name=bad),
    ):
        with pytest.raises(ConfigurationError, match="^name: expected a non-empty string"):
            make()
    assert check_name(None) is None and NoisyOracle(lambda e: 0.0).name == "NoisyOracle"
    assert ConsoleOracle(name="alice").name == "alice"


def test_info_statistic_checks_its_dim() -> None:
    traj = Trajectory(
        infos=[{"pos": np.array([1.0, 2.0, 3.0])}, {"pos": np.array([4.0, 5.0, 6.0])}],
        actions=[0, 0],
    )
    with pytest.raises(ShapeError, match="^dim: InfoStatistic\\('pos'.*holds 3; pass dim=3"):
        InfoStatistic("pos", "final")(traj)
    assert InfoStatistic("pos", "sum", dim=3)(traj).tolist() == [5.0, 7.0, 9.0]
    for bad in (True, 0, 1.0):
        with pytest.raises(ConfigurationError, match="^dim: "):
            InfoStatistic("pos", dim=bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("value", ["2.5", ["1", "2"], None, [1 + 2j]])
def test_compute_outcome_refuses_text_and_none(value: Any) -> None:
    with pytest.raises(ValueRangeError, match="^outcome_fn: f returned .*expected numbers"):
        compute_outcome(lambda t: value, Trajectory(), name="f")
    assert compute_outcome(lambda t: [True, 2], Trajectory(), name="f").tolist() == [1.0, 2.0]
