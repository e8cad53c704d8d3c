"""Tests of arl_wrappers.oracle: the Oracle protocol and the provided oracles."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from arl_wrappers.episode import Episode, Trajectory
from arl_wrappers.errors import ConfigurationError, ValueRangeError
from arl_wrappers.oracle import (
    BiasedRater,
    ConsoleOracle,
    GaussianRater,
    MistakeRater,
    MyopicRater,
    NoisyOracle,
    Oracle,
    QuantizedRater,
    SimulatedRater,
    SkippingRater,
    describe_episode,
    rater_name,
)


def neg_sq_norm(ep: Episode) -> float:
    """The paper's programmed reward R = -||o||^2."""
    return -float(np.sum(ep.outcome**2))


def first_entry(ep: Episode) -> float:
    return float(ep.outcome[0])


@pytest.fixture(scope="module")
def episodes() -> list[Episode]:
    rng = np.random.default_rng(11)
    return [Episode(outcome=o, episode_id=f"e{i}") for i, o in enumerate(rng.normal(size=(200, 3)))]


def rate_many(oracle: Oracle, episodes: list[Episode], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Ratings (as float, NaN for skipped) and truths over ``n`` calls cycling ``episodes``."""
    eps = [episodes[i % len(episodes)] for i in range(n)]
    ratings = np.array([np.nan if (r := oracle.rate(e)) is None else r for e in eps])
    return ratings, np.array([neg_sq_norm(e) for e in eps])


# ------------------------------------------------------------------ protocol


def test_protocol_is_structural() -> None:
    class MyOracle:
        def rate(self, episode: Episode) -> float | None:
            return 1.0

    assert isinstance(MyOracle(), Oracle)
    assert isinstance(NoisyOracle(neg_sq_norm), Oracle)
    assert isinstance(ConsoleOracle(), Oracle)
    assert not isinstance(object(), Oracle)
    assert rater_name(MyOracle()) == "MyOracle"
    assert rater_name(NoisyOracle(neg_sq_norm, name="expert-1")) == "expert-1"
    assert rater_name(NoisyOracle(neg_sq_norm)) == "NoisyOracle"
    assert rater_name(ConsoleOracle(name="alice")) == "alice"


def test_all_raters_share_one_base() -> None:
    for cls in (NoisyOracle, MyopicRater, SkippingRater, MistakeRater, QuantizedRater, BiasedRater):
        assert issubclass(cls, SimulatedRater)
    assert GaussianRater is NoisyOracle


# ------------------------------------------------------------------ NoisyOracle


def test_noisy_oracle_noise_statistics(episodes: list[Episode]) -> None:
    n, sigma = 20_000, 20.0
    ratings, truth = rate_many(NoisyOracle(neg_sq_norm, noise_std=sigma, seed=1), episodes, n)
    resid = ratings - truth
    assert abs(resid.mean()) < 4 * sigma / math.sqrt(n)  # ~0.57
    assert abs(resid.std(ddof=1) / sigma - 1) < 0.03  # sd of the sample sd ~ 0.5 %
    # Gaussian, not just the right two moments
    assert stats.kstest(resid / sigma, "norm").pvalue > 1e-4
    # independent of the episode: no correlation with the truth
    assert abs(np.corrcoef(resid, truth)[0, 1]) < 4 / math.sqrt(n)


def test_noisy_oracle_is_reproducible(episodes: list[Episode]) -> None:
    a, _ = rate_many(NoisyOracle(neg_sq_norm, seed=5), episodes, 300)
    b, _ = rate_many(NoisyOracle(neg_sq_norm, seed=5), episodes, 300)
    c, _ = rate_many(NoisyOracle(neg_sq_norm, seed=6), episodes, 300)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    # an explicit Generator is used as is
    g1, g2 = np.random.default_rng(9), np.random.default_rng(9)
    np.testing.assert_array_equal(
        rate_many(NoisyOracle(neg_sq_norm, seed=g1), episodes, 50)[0],
        rate_many(NoisyOracle(neg_sq_norm, seed=g2), episodes, 50)[0],
    )


def test_noisy_oracle_default_noise_and_zero_noise(episodes: list[Episode]) -> None:
    assert NoisyOracle(neg_sq_norm).noise_std == 20.0
    exact = NoisyOracle(neg_sq_norm, noise_std=0.0)
    ratings, truth = rate_many(exact, episodes, 200)
    np.testing.assert_array_equal(ratings, truth)
    ep = Episode(outcome=[1.0, -2.0, 0.5])
    assert exact.rate(ep) == -5.25


def test_noisy_oracle_clip_and_range(episodes: list[Episode]) -> None:
    ep = Episode(outcome=[0.0])

    def const(e: Episode) -> float:
        return 95.0

    clipped = NoisyOracle(const, noise_std=20.0, seed=0, rating_range=(-100, 100), clip=True)
    vals = np.array([clipped.rate(ep) for _ in range(2000)])
    assert vals.max() == 100.0 and vals.min() >= -100.0
    assert 0.3 < np.mean(vals == 100.0) < 0.5  # P(N(95, 20^2) > 100) = 0.40
    # without clip, out-of-range ratings are returned as they are
    loose = NoisyOracle(const, noise_std=20.0, seed=0, rating_range=(-100, 100))
    assert max(float(loose.rate(ep) or 0.0) for _ in range(200)) > 100.0


@pytest.mark.parametrize(
    ("kwargs", "error", "name"),
    [
        ({"reward_fn": 3.0}, ConfigurationError, "reward_fn"),
        ({"noise_std": -1.0}, ValueRangeError, "noise_std"),
        ({"noise_std": float("nan")}, ValueRangeError, "noise_std"),
        ({"seed": "abc"}, ConfigurationError, "seed"),
        ({"seed": -1}, ConfigurationError, "seed"),
        ({"rating_range": (1, -1)}, ValueRangeError, "rating_range"),
        ({"clip": True}, ConfigurationError, "clip"),
    ],
)
def test_noisy_oracle_rejects_bad_arguments(kwargs: dict, error: type, name: str) -> None:
    args = {"reward_fn": neg_sq_norm} | kwargs
    with pytest.raises(error, match=rf"^{name}:"):
        NoisyOracle(**args)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "high", None, [1.0, 2.0]])
def test_reward_fn_must_return_a_finite_number(bad: object) -> None:
    oracle = NoisyOracle(lambda ep: bad, noise_std=1.0, seed=0)
    with pytest.raises(ValueRangeError, match="^reward_fn:"):
        oracle.rate(Episode(outcome=[0.0]))


def test_reward_fn_may_return_numpy_scalar() -> None:
    oracle = NoisyOracle(lambda ep: np.float32(2.5), noise_std=0.0)
    assert oracle.rate(Episode(outcome=[0.0])) == 2.5


# ------------------------------------------------------------------ ConsoleOracle


def scripted(answers: Iterable[str]) -> tuple[list[str], Callable[[str], str]]:
    """An input_fn answering from ``answers`` (EOFError when exhausted), and its prompts."""
    prompts: list[str] = []
    it = iter(answers)

    def input_fn(prompt: str) -> str:
        prompts.append(prompt)
        try:
            return next(it)
        except StopIteration:
            raise EOFError from None

    return prompts, input_fn


def test_console_oracle_reasks_until_valid() -> None:
    printed: list[str] = []
    prompts, input_fn = scripted(["abc", "nan", "5000", "  12.5 "])
    oracle = ConsoleOracle(input_fn=input_fn, print_fn=printed.append)
    ep = Episode(outcome=[0.25, -1.5], episode_id="it3-7", true_return=-42.0)
    assert oracle.rate(ep) == 12.5
    assert len(prompts) == 4
    assert "[-1000, 1000]" in prompts[0] and "it3-7" in prompts[0]
    text = "\n".join(printed)
    assert "it3-7" in printed[0]
    assert "[0.25, -1.5]" in printed[0]
    assert "-42" in printed[0]
    assert "video" not in printed[0]
    errors = printed[1:]
    assert len(errors) == 3  # one message per invalid answer
    assert "'abc' is not a number" in errors[0]
    assert "'nan' is not a finite number" in errors[1]
    assert "5000 is outside the rating range" in errors[2]
    assert all("[-1000, 1000]" in e for e in errors), text


@pytest.mark.parametrize("answer", ["s", "S", "skip", " Skip "])
def test_console_oracle_skip(answer: str) -> None:
    _, input_fn = scripted([answer])
    oracle = ConsoleOracle(input_fn=input_fn, print_fn=lambda s: None)
    assert oracle.rate(Episode(outcome=[1.0])) is None


def test_console_oracle_eof_skips_with_message() -> None:
    printed: list[str] = []
    _, input_fn = scripted(["oops"])  # one invalid answer, then end of input
    oracle = ConsoleOracle(input_fn=input_fn, print_fn=printed.append)
    assert oracle.rate(Episode(outcome=[1.0], episode_id="last")) is None
    assert "end of file" in printed[-1] and "last" in printed[-1]


def test_console_oracle_range_bounds_inf_and_none() -> None:
    _, input_fn = scripted(["-inf", "10.5", "10"])
    oracle = ConsoleOracle((0, 10), input_fn=input_fn, print_fn=lambda s: None)
    assert oracle.rate(Episode(outcome=[1.0])) == 10.0  # inclusive upper bound
    _, input_fn = scripted(["-1000000"])
    free = ConsoleOracle(None, input_fn=input_fn, print_fn=lambda s: None)
    assert free.rate(Episode(outcome=[1.0])) == -1e6


def test_console_oracle_max_attempts_and_video_path(tmp_path: Path) -> None:
    printed: list[str] = []
    prompts, input_fn = scripted(["x", "y", "z", "1"])
    video = tmp_path / "it0-1.mp4"
    oracle = ConsoleOracle(
        input_fn=input_fn,
        print_fn=printed.append,
        max_attempts=2,
        video_path_fn=lambda ep: video,
    )
    assert oracle.rate(Episode(outcome=[1.0], episode_id="it0-1")) is None
    assert len(prompts) == 2
    assert str(video) in printed[0]
    assert "2 invalid answers" in printed[-1]
    # a video_path_fn returning None shows no video line
    _, input_fn = scripted(["3"])
    printed.clear()
    quiet = ConsoleOracle(input_fn=input_fn, print_fn=printed.append, video_path_fn=lambda ep: None)
    assert quiet.rate(Episode(outcome=[1.0])) == 3.0
    assert "video" not in printed[0]


def test_console_oracle_rejects_bad_arguments() -> None:
    with pytest.raises(ConfigurationError, match="^input_fn:"):
        ConsoleOracle(input_fn="stdin")
    with pytest.raises(ValueRangeError, match="^max_attempts:"):
        ConsoleOracle(max_attempts=0)
    with pytest.raises(ValueRangeError, match="^rating_range:"):
        ConsoleOracle(rating_range=(3, 3))


def test_describe_episode() -> None:
    ep = Episode(outcome=[1.0, 2.0, 1 / 3], episode_id="abc")
    text = describe_episode(ep, video_path="/tmp/v.mp4")
    assert text.splitlines() == [
        "Episode abc",
        "  outcome (d=3): [1, 2, 0.333333]",
        "  video: /tmp/v.mp4",
    ]


# ------------------------------------------------------------------ imperfect raters


def traj_episode(rewards: list[float], episode_id: str = "t") -> Episode:
    return Episode(outcome=[0.0], episode_id=episode_id, trajectory=Trajectory(rewards=rewards))


def test_myopic_rater_weights_recent_steps() -> None:
    ep = traj_episode([1.0, 2.0, 3.0, 4.0])
    # 0.5^3 * 1 + 0.5^2 * 2 + 0.5 * 3 + 1 * 4
    assert MyopicRater(gamma=0.5).rate(ep) == pytest.approx(6.125, abs=1e-12)
    assert MyopicRater(gamma=1.0).rate(ep) == pytest.approx(10.0, abs=1e-12)
    # normalised: T * weighted mean = 4 * 6.125 / 1.875
    assert MyopicRater(gamma=0.5, normalize=True).rate(ep) == pytest.approx(4 * 6.125 / 1.875)
    # a constant reward rates T * r for every gamma when normalised
    flat = traj_episode([2.0] * 10)
    assert MyopicRater(gamma=0.3, normalize=True).rate(flat) == pytest.approx(20.0)
    # the same total reward earned late rates higher than earned early
    late, early = traj_episode([0, 0, 0, 5.0]), traj_episode([5.0, 0, 0, 0])
    rater = MyopicRater(gamma=0.8)
    assert rater.rate(late) == pytest.approx(5.0) and rater.rate(early) == pytest.approx(5 * 0.8**3)


def test_myopic_rater_random_trajectories_match_hand_sum() -> None:
    rng = np.random.default_rng(4)
    rater = MyopicRater(gamma=0.9)
    for k in range(20):
        r = rng.normal(size=int(rng.integers(1, 50)))
        want = sum(0.9 ** (len(r) - 1 - t) * r[t] for t in range(len(r)))
        assert rater.rate(traj_episode(r.tolist(), f"r{k}")) == pytest.approx(want, rel=1e-12)


def test_myopic_rater_step_reward_fn_and_noise() -> None:
    ep = Episode(outcome=[3.0, 1.0], episode_id="x")
    rater = MyopicRater(lambda e: e.outcome, gamma=0.5)  # rewards (3, 1)
    assert rater.rate(ep) == pytest.approx(2.5)
    noisy = MyopicRater(lambda e: e.outcome, gamma=0.5, noise_std=2.0, seed=0)
    vals = np.array([noisy.rate(ep) for _ in range(4000)])
    assert abs(vals.mean() - 2.5) < 4 * 2.0 / math.sqrt(4000)
    assert abs(vals.std() / 2.0 - 1) < 0.05


def test_myopic_rater_errors() -> None:
    with pytest.raises(ValueRangeError, match="^episode:.*no trajectory"):
        MyopicRater(gamma=0.9).rate(Episode(outcome=[1.0], episode_id="bare"))
    with pytest.raises(ValueRangeError, match="^episode:.*no steps"):
        MyopicRater(gamma=0.9).rate(traj_episode([]))
    with pytest.raises(ValueRangeError, match="^step rewards:"):
        MyopicRater(gamma=0.9).rate(traj_episode([1.0, float("nan")]))
    for gamma in (0.0, 1.5, -0.1):
        with pytest.raises(ValueRangeError, match="^gamma:"):
            MyopicRater(gamma=gamma)
    with pytest.raises(ConfigurationError, match="^step_reward_fn:"):
        MyopicRater(step_reward_fn=[1, 2], gamma=0.5)


def test_skipping_rater_skips_exactly_below_threshold() -> None:
    rng = np.random.default_rng(2)
    eps = [Episode(outcome=[u], episode_id=f"u{i}") for i, u in enumerate(rng.uniform(size=5000))]
    rater = SkippingRater(first_entry, skip_below=0.25, noise_std=0.1, seed=3)
    out = [rater.rate(e) for e in eps]
    truth = np.array([e.outcome[0] for e in eps])
    skipped = np.array([r is None for r in out])
    # decided on the noiseless value: exactly the episodes below the threshold
    np.testing.assert_array_equal(skipped, truth < 0.25)
    assert abs(skipped.mean() - 0.25) < 4 * math.sqrt(0.25 * 0.75 / len(eps))
    # the rated ones carry the noise
    resid = np.array([r for r in out if r is not None]) - truth[~skipped]
    assert abs(resid.std() / 0.1 - 1) < 0.05
    # without noise they are exact
    exact = SkippingRater(first_entry, skip_below=0.25)
    assert exact.rate(eps[0]) == (None if truth[0] < 0.25 else truth[0])


@pytest.mark.parametrize("p", [0.0, 0.1, 0.3, 1.0])
def test_mistake_rater_uniform_rate(p: float) -> None:
    n = 20_000
    ep = Episode(outcome=[0.0])
    rater = MistakeRater(lambda e: 500.0, p, (-1000, 1000), seed=7)
    vals = np.array([rater.rate(ep) for _ in range(n)])
    mistakes = vals != 500.0  # a uniform draw equals 500 with probability 0
    tol = 4 * math.sqrt(p * (1 - p) / n) + 1e-12
    assert abs(mistakes.mean() - p) <= tol
    if p > 0:
        wrong = vals[mistakes]
        assert wrong.min() >= -1000 and wrong.max() <= 1000
        assert stats.kstest(wrong, stats.uniform(-1000, 2000).cdf).pvalue > 1e-4


def test_mistake_rater_mirror_mode() -> None:
    n, p = 10_000, 0.2
    ep = Episode(outcome=[0.0])
    rater = MistakeRater(lambda e: 700.0, p, (0, 1000), mode="mirror", seed=1)
    vals = np.array([rater.rate(ep) for _ in range(n)])
    assert set(np.unique(vals)) == {300.0, 700.0}  # 0 + 1000 - 700
    assert abs(np.mean(vals == 300.0) - p) < 4 * math.sqrt(p * (1 - p) / n)


def test_mistake_rater_arguments() -> None:
    with pytest.raises(ValueRangeError, match="^mistake_prob:"):
        MistakeRater(first_entry, 1.5, (0, 1))
    with pytest.raises(ConfigurationError, match="^rating_range:"):
        MistakeRater(first_entry, 0.1, None)
    with pytest.raises(ConfigurationError, match="^mode:"):
        MistakeRater(first_entry, 0.1, (0, 1), mode="flip")


def test_quantized_rater_values_on_grid() -> None:
    rng = np.random.default_rng(0)
    eps = [
        Episode(outcome=[u], episode_id=f"q{i}") for i, u in enumerate(rng.uniform(-1.2, 1.2, 3000))
    ]
    rater = QuantizedRater(first_entry, levels=5, rating_range=(-1, 1), noise_std=0.05, seed=0)
    grid = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    np.testing.assert_array_equal(rater.grid, grid)
    vals = np.array([rater.rate(e) for e in eps])
    assert set(np.unique(vals)) == set(grid)  # every level used, nothing off the grid
    # without noise: the nearest level, and out-of-range values go to the ends
    exact = QuantizedRater(first_entry, levels=5, rating_range=(-1, 1))
    for u, want in [(0.2, 0.0), (0.3, 0.5), (-0.74, -0.5), (-0.76, -1.0), (3.0, 1.0), (-9, -1.0)]:
        assert exact.rate(Episode(outcome=[u])) == want
    stars = QuantizedRater(first_entry, levels=5, rating_range=(1, 5))
    assert stars.rate(Episode(outcome=[3.6])) == 4.0
    for bad in (1, 2.5, True):
        with pytest.raises(ValueRangeError, match="^levels:"):
            QuantizedRater(first_entry, levels=bad, rating_range=(0, 1))


def test_biased_rater_exact_and_with_noise(episodes: list[Episode]) -> None:
    rater = BiasedRater(neg_sq_norm, scale=0.5, offset=10.0)
    for ep in episodes[:50]:
        assert rater.rate(ep) == 0.5 * neg_sq_norm(ep) + 10.0
    inverted = BiasedRater(first_entry, scale=-2.0, offset=1.0)
    assert inverted.rate(Episode(outcome=[3.0])) == -5.0
    # composition: biased and noisy
    n = 20_000
    noisy = BiasedRater(neg_sq_norm, scale=0.5, offset=10.0, noise_std=3.0, seed=2)
    ratings, truth = rate_many(noisy, episodes, n)
    resid = ratings - (0.5 * truth + 10.0)
    assert abs(resid.mean()) < 4 * 3.0 / math.sqrt(n)
    assert abs(resid.std(ddof=1) / 3.0 - 1) < 0.03
    with pytest.raises(ValueRangeError, match="^scale:"):
        BiasedRater(neg_sq_norm, scale=float("inf"))


def test_imperfect_raters_are_reproducible(episodes: list[Episode]) -> None:
    def make() -> list[SimulatedRater]:
        return [
            SkippingRater(neg_sq_norm, -3.0, noise_std=1.0, seed=4),
            MistakeRater(neg_sq_norm, 0.3, (-20, 5), noise_std=1.0, seed=4),
            QuantizedRater(neg_sq_norm, 11, (-10, 0), noise_std=1.0, seed=4),
            BiasedRater(neg_sq_norm, 2.0, 1.0, noise_std=1.0, seed=4),
        ]

    for a, b in zip(make(), make(), strict=True):
        ra, _ = rate_many(a, episodes, 200)
        rb, _ = rate_many(b, episodes, 200)
        np.testing.assert_array_equal(ra, rb)
