"""arl_wrappers.ui.ReplayOptions: the replay options as one group, or as keywords."""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("imageio.v3")

from test_ui_replay import CounterEnv, counter_episode  # noqa: E402

from arl_wrappers import Trajectory  # noqa: E402
from arl_wrappers.errors import ConfigurationError, ValueRangeError  # noqa: E402
from arl_wrappers.ui import ReplayOptions  # noqa: E402
from arl_wrappers.ui import options as options_mod  # noqa: E402
from arl_wrappers.ui import replay as replay_mod  # noqa: E402
from arl_wrappers.ui.options import RendererOptions, merge_options  # noqa: E402
from arl_wrappers.ui.replay import (  # noqa: E402
    EpisodeRenderer,
    ReplayWarning,
    render_episode,
    replay_episode,
)


def final_x(traj: Trajectory) -> np.ndarray:
    return np.array([traj.observations[-1][0], len(traj.actions)], dtype=np.float64)


def replayed(**kwargs: Any) -> tuple[Any, list[np.ndarray]]:
    frames: list[np.ndarray] = []
    result = replay_episode(counter_episode(), frame_callback=frames.append, **kwargs)
    return result, frames


# ------------------------------------------------------- the same replay either way
def test_options_replay_like_keywords() -> None:
    keywords = {"env_factory": CounterEnv, "outcome_fn": final_x, "frame_skip": 2, "warn": False}
    by_kw, frames_kw = replayed(**keywords)
    by_opts, frames_opts = replayed(options=ReplayOptions(**keywords))
    mixed, frames_mixed = replayed(
        options=ReplayOptions(frame_skip=2), outcome_fn=final_x, env_factory=CounterEnv, warn=False
    )
    for result, frames in ((by_opts, frames_opts), (mixed, frames_mixed)):
        assert result.check == by_kw.check
        assert result.check.compared == "outcome_fn" and result.check.matched is True
        assert result.n_frames == by_kw.n_frames == 4  # reset, after steps 2, 4 and 5
        assert len(frames) == len(frames_kw) == 4
        assert all(np.array_equal(a, b) for a, b in zip(frames, frames_kw, strict=True))
        np.testing.assert_array_equal(
            np.ravel(result.trajectory.observations), np.ravel(by_kw.trajectory.observations)
        )
        assert result.trajectory.rewards == by_kw.trajectory.rewards
        assert result.episode_return == by_kw.episode_return
    # the frames differ from step to step: the equality above is not vacuous
    assert not np.array_equal(frames_kw[0], frames_kw[-1])


def test_positional_env_factory_and_options_tolerances() -> None:
    ep = counter_episode()
    plain = replay_episode(ep, lambda: CounterEnv(drift=1e-4), warn=False)
    assert plain.check.matched is False  # 1e-4 off with the default atol 1e-6
    loose = replay_episode(ep, lambda: CounterEnv(drift=1e-4), options=ReplayOptions(atol=1e-3))
    assert loose.check.matched is True and loose.check.error == pytest.approx(1e-4)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ReplayWarning)  # warn=False in the options: silent
        replay_episode(ep, lambda: CounterEnv(drift=0.5), options=ReplayOptions(warn=False))
    with pytest.warns(ReplayWarning, match="differs from the recorded outcome"):
        replay_episode(ep, options=ReplayOptions(env_factory=lambda: CounterEnv(drift=0.5)))


def test_render_episode_and_renderer_take_options(tmp_path: Path) -> None:
    ep = counter_episode()
    opts = ReplayOptions(env_factory=CounterEnv, frame_skip=2)
    by_kw = render_episode(ep, tmp_path / "kw", env_factory=CounterEnv, frame_skip=2, formats="gif")
    by_opts = render_episode(ep, tmp_path / "opts", options=opts, formats="gif")
    assert by_opts.n_frames == by_kw.n_frames == 4
    assert by_opts.fps == by_kw.fps == pytest.approx(5.0)  # render_fps 10 / frame_skip 2
    assert by_opts.check == by_kw.check and by_opts.check.matched is True
    assert by_opts.path.read_bytes() == by_kw.path.read_bytes()

    renderer = EpisodeRenderer(tmp_path / "run", options=opts, formats="gif")
    assert renderer.options is opts
    assert renderer.frame_skip == 2 and renderer.env_factory is CounterEnv
    assert renderer.atol == 1e-6 and renderer.make_kwargs is None
    rendered = renderer.render(ep)
    assert rendered is not None and rendered.n_frames == 4
    renderer.frame_skip = 5  # an attribute set replaces the options, checked
    assert renderer.options == opts.replace(frame_skip=5) and opts.frame_skip == 2
    with pytest.raises(ValueRangeError, match="frame_skip"):
        renderer.frame_skip = 0
    assert renderer.frame_skip == 5


def test_renderer_keywords_as_the_web_oracle_passes_them(tmp_path: Path) -> None:
    render_opts = RendererOptions(env_factory=CounterEnv, frame_skip=3)
    renderer = EpisodeRenderer(
        tmp_path,
        env_factory=render_opts.env_factory,
        outcome_fn=render_opts.outcome_fn,
        make_kwargs=render_opts.make_kwargs,
        frame_skip=render_opts.frame_skip,
    )
    assert renderer.options == render_opts.replay_options
    assert renderer.options == ReplayOptions(env_factory=CounterEnv, frame_skip=3)
    rendered = renderer.render(counter_episode())
    assert rendered is not None and rendered.n_frames == 3  # reset, after steps 3 and 5


# ---------------------------------------------------------------------- refusals
def test_a_field_given_twice_is_refused_by_name() -> None:
    ep = counter_episode()
    with pytest.raises(ConfigurationError, match=r"^frame_skip: given both as a keyword and in"):
        replay_episode(ep, CounterEnv, options=ReplayOptions(frame_skip=2), frame_skip=3)
    with pytest.raises(ConfigurationError, match=r"^env_factory: given both"):
        replay_episode(ep, CounterEnv, options=ReplayOptions(env_factory=CounterEnv))
    with pytest.raises(ConfigurationError, match=r"^warn: given both"):
        render_episode(ep, ".", options=ReplayOptions(warn=False), warn=False)
    with pytest.raises(ConfigurationError, match=r"^atol: given both"):
        EpisodeRenderer(".", options=ReplayOptions(atol=0.1), atol=0.2)
    with pytest.raises(ConfigurationError, match=r"^options: expected a ReplayOptions"):
        replay_episode(ep, CounterEnv, options={"frame_skip": 2})  # type: ignore[arg-type]
    # a field left at its default in the options may be given as a keyword
    result = replay_episode(ep, CounterEnv, options=ReplayOptions(warn=False), frame_skip=2)
    assert result.check.matched is True


def test_an_unknown_keyword_is_a_type_error_naming_it() -> None:
    ep = counter_episode()
    with pytest.raises(
        TypeError,
        match=r"^replay_episode\(\) got an unexpected keyword "
        r"argument 'frameskip'$",
    ):
        replay_episode(ep, CounterEnv, frameskip=2)  # type: ignore[call-arg]
    with pytest.raises(TypeError, match=r"^render_episode\(\) .* 'fsp'$"):
        render_episode(ep, ".", fsp=1)  # type: ignore[call-arg]
    with pytest.raises(TypeError, match=r"^EpisodeRenderer\(\) .* 'colour'$"):
        EpisodeRenderer(".", colour="red")  # type: ignore[call-arg]


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2", None])
def test_frame_skip_is_an_int_of_at_least_one(bad: Any) -> None:
    message = "^" + re.escape(f"frame_skip: expected an int >= 1, got {bad!r}") + "$"
    with pytest.raises(ValueRangeError, match=message):
        ReplayOptions(frame_skip=bad)
    with pytest.raises(ValueRangeError, match=message):  # the keyword: the same error
        replay_episode(counter_episode(), CounterEnv, frame_skip=bad)
    with pytest.raises(ValueRangeError, match=message):
        ReplayOptions().replace(frame_skip=bad)
    with pytest.raises(ValueRangeError, match=message):  # and for the web oracle's group
        RendererOptions(frame_skip=bad)


def test_other_fields_are_checked() -> None:
    with pytest.raises(ConfigurationError, match=r"^outcome_fn: expected a callable"):
        ReplayOptions(outcome_fn=[1, 2])  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match=r"^env_factory: expected a callable"):
        EpisodeRenderer(".", env_factory="CartPole-v1")  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match=r"^restore_state: expected a callable"):
        ReplayOptions(restore_state=1)  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match=r"^make_kwargs: expected a mapping"):
        ReplayOptions(make_kwargs=[("width", 3)])  # type: ignore[arg-type]
    for name, bad in (("atol", -1e-9), ("rtol", float("nan")), ("atol", True), ("rtol", "0")):
        with pytest.raises(ValueRangeError, match=rf"^{name}: expected a number >= 0"):
            ReplayOptions(**{name: bad})
    assert ReplayOptions(atol=0, rtol=np.float32(1e-3)).atol == 0


# ---------------------------------------------------------------------- the group
def test_replace_copies_and_checks() -> None:
    size = {"width": 32}
    opts = ReplayOptions(make_kwargs=size, frame_skip=2)
    size["width"] = 64  # the options hold a copy
    assert opts.make_kwargs == {"width": 32}
    wider = opts.replace(make_kwargs={"width": 48}, warn=False)
    assert wider.make_kwargs == {"width": 48} and wider.warn is False
    assert wider.frame_skip == 2 and opts.make_kwargs == {"width": 32} and opts.warn is True
    assert opts.replace() == opts and opts.replace() is not opts
    with pytest.raises(TypeError):
        opts.replace(frameskip=3)
    with pytest.raises(AttributeError):  # frozen
        opts.frame_skip = 3  # type: ignore[misc]
    merged = ReplayOptions.merged(opts, {"atol": 0.5})
    assert merged == opts.replace(atol=0.5)
    assert ReplayOptions.merged(None, {}) == ReplayOptions()
    assert ReplayOptions.merged(opts, {}) is opts


def test_renderer_options_build_replay_options() -> None:
    ro = RendererOptions(env_factory=CounterEnv, outcome_fn=final_x, frame_skip=4)
    assert ro.replay_options == ReplayOptions(
        env_factory=CounterEnv, outcome_fn=final_x, frame_skip=4
    )
    assert RendererOptions(make_kwargs={"w": 1}).replay_options == ReplayOptions(
        make_kwargs={"w": 1}
    )
    # make_kwargs are the default gym.make factory's: refused next to an env_factory
    for cls in (RendererOptions, ReplayOptions):
        with pytest.raises(ConfigurationError, match=r"^make_kwargs: keywords of the default"):
            cls(env_factory=CounterEnv, make_kwargs={"w": 1})
    with pytest.raises(ConfigurationError, match=r"^make_kwargs: keywords of the default"):
        ReplayOptions(env_factory=CounterEnv).replace(make_kwargs={})
    render, _ = merge_options(None, None, {"frame_skip": 2, "port": 5})
    assert render.replay_options.frame_skip == 2
    with pytest.raises(
        ConfigurationError,
        match=r"^frame_skip: given both as a keyword and in "
        "renderer_options",
    ):
        merge_options(RendererOptions(frame_skip=3), None, {"frame_skip": 2})


def test_exported() -> None:
    from arl_wrappers import ui

    assert "ReplayOptions" in ui.__all__
    assert ui.ReplayOptions is replay_mod.ReplayOptions is options_mod.ReplayOptions
