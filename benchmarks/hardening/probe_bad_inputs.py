"""Probe the public API, the CLI and the files with bad input; count the clear errors.

Each probe makes one bad call and is classified:

- ``clear``: an ``ARLError`` whose message names the argument (or, for the CLI, a
  non-zero exit with the flag named on stderr and no traceback);
- ``vague``: an ``ARLError`` (or a clean CLI error) that does not name the argument;
- ``raw``: any other exception (a dependency's error, a traceback);
- ``silent``: accepted — no error, or a non-finite result.

Run it on a checkout (``python benchmarks/hardening/probe_bad_inputs.py``); with
``PYTHONPATH`` pointing at another checkout it probes that one. ``--json F`` writes the
per-probe table.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import sqlite3
import sys
import tempfile
import traceback
import warnings
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

import arl_wrappers as arl
from arl_wrappers.errors import ARLError

Probe = tuple[str, str, str, Callable[[], Any]]  # (group, description, argument, call)

BAD_ARRAYS: list[tuple[str, Any]] = [
    ("NaN entry", [[0.0, float("nan")]]),
    ("inf entry", [[0.0, float("inf")]]),
    ("wrong width", [[0.0, 1.0, 2.0]]),
    ("3-D", np.zeros((1, 2, 2))),
    ("empty", np.zeros((0, 2))),
    ("strings", [["a", "b"]]),
    ("None", None),
    ("object array", np.array([[object(), object()]], dtype=object)),
    ("huge 1e300", [[1e300, -1e300]]),
    ("ragged", [[0.0, 1.0], [1.0]]),
]
BAD_RATINGS: list[tuple[str, Any]] = [
    ("NaN", [float("nan")]),
    ("inf", [float("inf")]),
    ("huge 1e200", [1e200]),
    ("near 1e160", [1e160]),
    ("string", ["good"]),
    ("None", None),
    ("wrong length", [1.0, 2.0]),
    ("2-D", [[1.0]]),
]


def _finite(x: Any) -> bool:
    if isinstance(x, torch.Tensor):
        return bool(torch.isfinite(x).all())
    if isinstance(x, tuple | list):
        return all(_finite(v) for v in x)
    if isinstance(x, np.ndarray):
        return bool(np.isfinite(x).all())
    if isinstance(x, float):
        return math.isfinite(x)
    return True


def _fitted_model() -> Any:
    m = arl.GPRewardModel(2)
    m.add(np.array([[0.0, 0.0], [1.0, 0.5], [0.3, 0.9]]), np.array([1.0, 2.0, 0.5]))
    m.fit()
    return m


def _episode(outcome: Any, eid: str) -> Any:
    return arl.Episode(outcome=np.asarray(outcome, dtype=float), episode_id=eid)


class _CountingOracle:
    def __init__(self) -> None:
        self.calls = 0

    def rate(self, episode: Any) -> float:
        self.calls += 1
        return float(np.sum(episode.outcome))


def model_probes(tmp: Path) -> list[Probe]:
    from arl_wrappers.acquisition import EI, EPD, PI, UCB, Hedge

    probes: list[Probe] = []
    for desc, arr in BAD_ARRAYS:
        probes.append(
            (
                "model",
                f"add(outcomes={desc})",
                "outcomes",
                lambda a=arr: arl.GPRewardModel(2).add(a, [1.0]),
            )
        )
        probes.append(
            ("model", f"observe({desc})", "outcomes", lambda a=arr: arl.GPRewardModel(2).observe(a))
        )
        probes.append(
            ("model", f"predict({desc})", "outcomes", lambda a=arr: _fitted_model().predict(a))
        )
        probes.append(
            (
                "model",
                f"condition(outcomes={desc})",
                "outcomes",
                lambda a=arr: _fitted_model().condition(a, [1.0]),
            )
        )
    for desc, r in BAD_RATINGS:

        def add_fit_predict(r: Any = r) -> Any:
            m = arl.GPRewardModel(2)
            m.add(np.array([[0.0, 0.0]]), r)
            m.add(np.array([[1.0, 1.0], [0.5, 0.2]]), np.array([1.0, 2.0]))
            m.fit()
            return m.predict(np.array([[0.2, 0.2]]), observation_noise=True)

        probes.append(("model", f"add(ratings={desc}) + fit + predict", "ratings", add_fit_predict))
    for kw, val in [
        ("outcome_dim", 0),
        ("outcome_dim", "2"),
        ("outcome_dim", 2.5),
        ("noise_floor", -1.0),
        ("noise_floor", float("nan")),
        ("n_restarts", 0),
        ("max_iter", -5),
        ("device", "nosuchdevice"),
        ("optimizer", "adam"),
        ("hyperpriors", {"length": (0, 1)}),
        ("seed", "x"),
    ]:
        args: dict[str, Any] = {"outcome_dim": 2}
        args[kw] = val
        probes.append(
            ("model", f"GPRewardModel({kw}={val!r})", kw, lambda a=args: arl.GPRewardModel(**a))
        )
    for kw, val in [
        ("lengthscale", -1.0),
        ("lengthscale", [1.0, 2.0, 3.0]),
        ("outputscale", 0.0),
        ("noise", float("inf")),
        ("noise", "x"),
    ]:
        probes.append(
            (
                "model",
                f"set_hyperparameters({kw}={val!r})",
                kw,
                lambda k=kw, v=val: _fitted_model().set_hyperparameters(**{k: v}),
            )
        )
    probes.append(("model", "fit() with no ratings", "fit", lambda: arl.GPRewardModel(2).fit()))

    # files
    def save_missing_folder() -> None:
        _fitted_model().save(tmp / "no" / "such" / "folder" / "m.pt")

    def save_to_folder() -> None:
        _fitted_model().save(tmp)

    def save_under_file() -> None:
        f = tmp / "plain.txt"
        f.write_text("x")
        _fitted_model().save(f / "m.pt")

    def load_garbage() -> Any:
        p = tmp / "garbage.pt"
        p.write_bytes(b"not a model at all")
        return arl.GPRewardModel.load(p)

    def load_missing() -> Any:
        return arl.GPRewardModel.load(tmp / "missing.pt")

    def load_nan_rating() -> Any:
        m = _fitted_model()
        state = m.state_dict()
        state["train_y"] = state["train_y"].clone()
        state["train_y"][0] = float("nan")
        p = tmp / "nan.pt"
        torch.save(state, p)
        return arl.GPRewardModel.load(p).predict(np.array([[0.1, 0.1]]))

    def load_neg_noise() -> Any:
        state = _fitted_model().state_dict()
        state["noise"] = -1.0
        p = tmp / "neg.pt"
        torch.save(state, p)
        return arl.GPRewardModel.load(p).predict(np.array([[0.1, 0.1]]))

    def load_bad_shape() -> Any:
        state = _fitted_model().state_dict()
        state["train_x"] = torch.zeros(3, 5, dtype=torch.float64)
        p = tmp / "shape.pt"
        torch.save(state, p)
        return arl.GPRewardModel.load(p).predict(np.array([[0.1, 0.1]]))

    def load_missing_key() -> Any:
        state = _fitted_model().state_dict()
        del state["train_y"]
        p = tmp / "key.pt"
        torch.save(state, p)
        return arl.GPRewardModel.load(p)

    probes += [
        ("files", "save into a missing folder", "path", save_missing_folder),
        ("files", "save onto a folder", "path", save_to_folder),
        ("files", "save under a regular file", "path", save_under_file),
        ("files", "load a garbage file", "path", load_garbage),
        ("files", "load a missing file", "path", load_missing),
        ("files", "load a model with a NaN rating", "path", load_nan_rating),
        ("files", "load a model with negative noise", "path", load_neg_noise),
        ("files", "load a model with mismatched shapes", "path", load_bad_shape),
        ("files", "load a model with a key missing", "path", load_missing_key),
    ]

    # acquisition constructors
    for cls, kw, val in [
        (PI, "xi", float("nan")),
        (PI, "threshold", -1.0),
        (EI, "xi", "x"),
        (UCB, "delta", 0.0),
        (UCB, "delta", 2.0),
        (UCB, "v", -1.0),
        (EPD, "kappa", -0.1),
        (EPD, "strategy", "median"),
        (EPD, "n_samples", 0),
        (EPD, "epsilon", 0.0),
        (EPD, "max_elements", 0),
        (Hedge, "eta", -1.0),
    ]:
        probes.append(
            (
                "acquisition",
                f"{cls.__name__}({kw}={val!r})",
                kw,
                lambda c=cls, k=kw, v=val: c(**{k: v}),
            )
        )
    for desc, arr in BAD_ARRAYS[:6]:
        probes.append(
            (
                "acquisition",
                f"PI().score(candidates={desc})",
                "candidates",
                lambda a=arr: PI().score(_fitted_model(), a),
            )
        )
    return probes


def oracle_probes() -> list[Probe]:
    probes: list[Probe] = []
    for kw, val in [
        ("reward_fn", 3),
        ("noise_std", -1.0),
        ("noise_std", float("nan")),
        ("rating_range", (1.0, 0.0)),
        ("rating_range", "ab"),
        ("seed", "x"),
        ("clip", True),
    ]:
        args: dict[str, Any] = {"reward_fn": lambda ep: 1.0}
        args[kw] = val
        probes.append(
            ("oracle", f"NoisyOracle({kw}={val!r})", kw, lambda a=args: arl.NoisyOracle(**a))
        )

    def nan_reward() -> Any:
        return arl.NoisyOracle(lambda ep: float("nan")).rate(_episode([0.0, 0.0], "e"))

    def str_reward() -> Any:
        return arl.NoisyOracle(lambda ep: "high").rate(_episode([0.0, 0.0], "e"))

    probes += [
        ("oracle", "rate() with a reward_fn returning NaN", "reward_fn", nan_reward),
        ("oracle", "rate() with a reward_fn returning a string", "reward_fn", str_reward),
    ]
    for kw, val in [
        ("outcome", [float("nan")]),
        ("outcome", [[1.0, 2.0]]),
        ("episode_id", 5),
        ("episode_id", ""),
        ("true_return", float("inf")),
        ("true_return", "x"),
    ]:
        args = {"outcome": [0.0, 0.0]}
        args[kw] = val
        probes.append(("episode", f"Episode({kw}={val!r})", kw, lambda a=args: arl.Episode(**a)))
    return probes


def store_probes(tmp: Path) -> list[Probe]:
    probes: list[Probe] = []
    n = [0]

    def fresh() -> Any:
        n[0] += 1
        return arl.RatingStore(tmp / f"s{n[0]}.db")

    for kw, val in [
        ("outcome", [float("nan"), 0.0]),
        ("outcome", "ab"),
        ("rating", float("nan")),
        ("rating", "good"),
        ("episode_id", ""),
        ("episode_id", 3),
        ("metadata", {"f": object()}),
        ("metadata", [1, 2]),
        ("rater", 5),
    ]:
        args: dict[str, Any] = {"outcome": [0.0, 0.0], "rating": 1.0, "episode_id": "e0"}
        args[kw] = val
        probes.append(("store", f"add({kw}={val!r})", kw, lambda a=args: fresh().add(**a)))

    def dim_mismatch() -> None:
        s = fresh()
        s.add([0.0, 0.0], 1.0, episode_id="a")
        s.add([0.0, 0.0, 0.0], 1.0, episode_id="b")

    def range_violation() -> None:
        arl.RatingStore(tmp / "r.db", rating_range=(0, 10)).add([0.0], 11.0, episode_id="a")

    probes += [
        ("store", "add with another outcome length", "outcome", dim_mismatch),
        ("store", "add outside rating_range", "rating", range_violation),
    ]
    for kw, val in [
        ("path", 3),
        ("run_id", ""),
        ("run_id", "all"),
        ("rating_range", (2, 1)),
        ("outcome_dim", 0),
    ]:
        args = {"path": tmp / "c.db"}
        args[kw] = val
        probes.append(
            ("store", f"RatingStore({kw}={val!r})", kw, lambda a=args: arl.RatingStore(**a))
        )

    def not_sqlite() -> Any:
        p = tmp / "text.db"
        p.write_text("hello, not a database\n" * 100)
        return arl.RatingStore(p)

    def wrong_schema() -> Any:
        p = tmp / "schema.db"
        s = arl.RatingStore(p)
        s.add([0.0], 1.0, episode_id="a")
        s.close()
        with sqlite3.connect(p) as conn:
            conn.execute("ALTER TABLE ratings RENAME TO ratings_old")
            conn.execute("CREATE TABLE ratings (x INTEGER)")
        arl.RatingStore(p).add([0.0], 2.0, episode_id="b")

    def tampered_row() -> Any:
        p = tmp / "tamper.db"
        s = arl.RatingStore(p)
        s.add([0.0, 1.0], 1.0, episode_id="a")
        s.close()
        with sqlite3.connect(p) as conn:
            cols = [r[1] for r in conn.execute("PRAGMA table_info(ratings)")]
            col = "outcome" if "outcome" in cols else [c for c in cols if "outcome" in c][0]
            conn.execute(f"UPDATE ratings SET {col} = '[1.0, '")
        return arl.RatingStore(p).load()

    def tampered_nan() -> Any:
        p = tmp / "tamper2.db"
        s = arl.RatingStore(p)
        s.add([0.0, 1.0], 1.0, episode_id="a")
        s.close()
        with sqlite3.connect(p) as conn:
            cols = [r[1] for r in conn.execute("PRAGMA table_info(ratings)")]
            col = "outcome" if "outcome" in cols else [c for c in cols if "outcome" in c][0]
            conn.execute(f"UPDATE ratings SET {col} = '[NaN, 1.0]'")
        x, y = arl.RatingStore(p).load()
        return x, y

    def export_unknown_run() -> Any:
        s = fresh()
        s.add([0.0], 1.0, episode_id="a")
        return s.export_csv(tmp / "exp.csv", run_id="nosuch") or None

    probes += [
        ("store", "open a text file as a store", "path", not_sqlite),
        ("store", "open a store whose schema was changed", "path", wrong_schema),
        ("store", "load a row with broken JSON", "outcome", tampered_row),
        ("store", "load a row with a NaN outcome", "outcome", tampered_nan),
        ("store", "export_csv of a run that does not exist", "run_id", export_unknown_run),
    ]
    return probes


def learner_probes(tmp: Path) -> list[Probe]:
    probes: list[Probe] = []
    n = [0]

    def path() -> Path:
        n[0] += 1
        return tmp / f"l{n[0]}.db"

    def learner(**kw: Any) -> Any:
        kw.setdefault("oracle", _CountingOracle())
        return arl.ActiveRewardLearner(arl.GPRewardModel(2), **kw)

    for kw, val in [
        ("oracle", 3),
        ("acquisition", "nosuch"),
        ("history", -1),
        ("max_queries", -1),
        ("run_id", ""),
        ("seed_ratings", "oops"),
        ("store", 12),
    ]:
        probes.append(
            (
                "learner",
                f"ActiveRewardLearner({kw}={val!r})",
                kw,
                lambda k=kw, v=val: learner(**{k: v}),
            )
        )

    def run_id_ignored() -> None:
        p = path()
        s = arl.RatingStore(p, run_id="a")
        s.add([0.0, 0.0], 1.0, episode_id="x")
        lrn = learner(store=s, run_id="b", resume=True)
        if lrn.model.n_ratings:  # resumed run "a" although run "b" was asked for
            return None
        raise AssertionError("unexpected")  # pragma: no cover

    def misspelled_seed() -> None:
        p = path()
        s = arl.RatingStore(p, run_id="box")
        s.add([0.0, 0.0], 1.0, episode_id="x")
        s.close()
        learner(store=p, run_id="pestle", seed_ratings=["bxo"])

    def resume_twice() -> None:
        p = path()
        s = arl.RatingStore(p, run_id="r")
        s.add([0.0, 0.0], 1.0, episode_id="x")
        s.close()
        model = arl.GPRewardModel(2)
        arl.ActiveRewardLearner(model, _CountingOracle(), store=p, run_id="r", resume=True)
        arl.ActiveRewardLearner(model, _CountingOracle(), store=p, run_id="r", resume=True)
        if model.n_ratings == 2:
            return None
        raise AssertionError("no duplicate")

    def update_none() -> None:
        learner().update(None)

    def update_bad_items() -> None:
        learner().update([1, 2, 3])

    def update_wrong_dim() -> None:
        learner().update([_episode([0.0, 0.0, 0.0], "a")])

    def reused_id() -> None:
        from arl_wrappers.acquisition import PI

        oracle = _CountingOracle()  # PI without a threshold: the one episode is asked
        lrn = learner(oracle=oracle, store=path(), acquisition=PI(threshold=None))
        lrn.update([_episode([0.0, 0.0], "same")])
        before = oracle.calls
        lrn.update([_episode([5.0, -3.0], "same")])
        if oracle.calls == before:
            return None  # silently treated as rated
        return None

    def store_other_dim() -> None:
        p = path()
        s = arl.RatingStore(p)
        s.add([0.0, 0.0, 0.0], 1.0, episode_id="x")
        s.close()
        oracle = _CountingOracle()
        lrn = learner(oracle=oracle, store=p)
        try:
            lrn.update([_episode([0.0, 0.0], "a"), _episode([1.0, 1.0], "b")])
        except ARLError:
            if oracle.calls:
                raise AssertionError("asked the oracle, then failed to store") from None
            raise

    probes += [
        ("learner", "RatingStore(run_id='a') object with run_id='b'", "run_id", run_id_ignored),
        ("learner", "seed_ratings with a misspelled run", "seed_ratings", misspelled_seed),
        ("learner", "resume twice into one model", "resume", resume_twice),
        ("learner", "update(None)", "episodes", update_none),
        ("learner", "update([1, 2, 3])", "episodes", update_bad_items),
        ("learner", "update with outcomes of another length", "outcome", update_wrong_dim),
        ("learner", "episode id reused with a new outcome", "episode_id", reused_id),
        ("learner", "store holding another outcome_dim", "store", store_other_dim),
    ]
    return probes


def wrapper_probes() -> list[Probe]:
    import gymnasium as gym

    from arl_wrappers.outcomes import EpisodeLength

    def frozen() -> Any:
        return arl.ActiveRewardLearner(arl.GPRewardModel(1), _CountingOracle())

    probes: list[Probe] = [
        (
            "wrappers",
            "OutcomeWrapper(env=None)",
            "env",
            lambda: arl.OutcomeWrapper(None, EpisodeLength()),
        ),
        (
            "wrappers",
            "OutcomeWrapper(outcome_fn=3)",
            "outcome_fn",
            lambda: arl.OutcomeWrapper(gym.make("CartPole-v1"), 3),
        ),
        (
            "wrappers",
            "OutcomeWrapper(info_key=5)",
            "info_key",
            lambda: arl.OutcomeWrapper(gym.make("CartPole-v1"), EpisodeLength(), info_key=5),
        ),
        (
            "wrappers",
            "ActiveRewardWrapper(learner=3)",
            "learner",
            lambda: arl.ActiveRewardWrapper(gym.make("CartPole-v1"), EpisodeLength(), 3),
        ),
        (
            "wrappers",
            "ActiveRewardWrapper(update_every=0)",
            "update_every",
            lambda: arl.ActiveRewardWrapper(
                gym.make("CartPole-v1"), EpisodeLength(), frozen(), update_every=0
            ),
        ),
        (
            "wrappers",
            "ActiveRewardWrapper(update_every=True)",
            "update_every",
            lambda: arl.ActiveRewardWrapper(
                gym.make("CartPole-v1"), EpisodeLength(), frozen(), update_every=True
            ),
        ),
        (
            "wrappers",
            "ActiveRewardWrapper(auto_update='no')",
            "auto_update",
            lambda: arl.ActiveRewardWrapper(
                gym.make("CartPole-v1"), EpisodeLength(), frozen(), auto_update="no"
            ),
        ),
        (
            "wrappers",
            "ActiveRewardWrapper(policy_update=5)",
            "policy_update",
            lambda: arl.ActiveRewardWrapper(
                gym.make("CartPole-v1"), EpisodeLength(), frozen(), policy_update=5
            ),
        ),
    ]
    return probes


def cli_probes(tmp: Path) -> list[tuple[str, str, str, list[str]]]:
    db = tmp / "cli.db"
    s = arl.RatingStore(db, run_id="run1")
    s.add([0.0], 1.0, episode_id="a")
    s.close()
    text = tmp / "text.db"
    text.write_text("not sqlite\n" * 50)
    res = str(tmp / "results")
    return [
        (
            "cli",
            "reproduce --seeds 0 --quick",
            "--seeds",
            [
                "reproduce",
                "fig4_acquisition",
                "--seeds",
                "0",
                "--quick",
                "--out",
                res,
                "--no-progress",
            ],
        ),
        (
            "cli",
            "reproduce --seeds -2 --quick",
            "--seeds",
            [
                "reproduce",
                "fig4_acquisition",
                "--seeds",
                "-2",
                "--quick",
                "--out",
                res,
                "--no-progress",
            ],
        ),
        (
            "cli",
            "reproduce --seed-list a,b",
            "--seed-list",
            ["reproduce", "--seed-list", "a,b", "fig4_acquisition", "--quick", "--out", res],
        ),
        (
            "cli",
            "reproduce --seed-list ''",
            "--seed-list",
            ["reproduce", "--seed-list", ",", "fig4_acquisition", "--quick", "--out", res],
        ),
        (
            "cli",
            "reproduce --workers 0",
            "--workers",
            [
                "reproduce",
                "fig4_acquisition",
                "--workers",
                "0",
                "--quick",
                "--seeds",
                "1",
                "--out",
                res,
            ],
        ),
        (
            "cli",
            "reproduce --workers -3",
            "--workers",
            [
                "reproduce",
                "fig4_acquisition",
                "--workers",
                "-3",
                "--quick",
                "--seeds",
                "1",
                "--out",
                res,
            ],
        ),
        ("cli", "reproduce nosuch", "name", ["reproduce", "nosuch", "--quick", "--out", res]),
        (
            "cli",
            "reproduce --out under a file",
            "--out",
            ["reproduce", "fig4_acquisition", "--quick", "--out", str(text / "x")],
        ),
        (
            "cli",
            "demo --iterations -1",
            "--iterations",
            ["demo", "--iterations", "-1", "--out", str(tmp / "demo")],
        ),
        (
            "cli",
            "demo --iterations 0",
            "--iterations",
            ["demo", "--iterations", "0", "--out", str(tmp / "demo")],
        ),
        ("cli", "demo --out under a file", "--out", ["demo", "--quick", "--out", str(text / "d")]),
        (
            "cli",
            "ratings list --store typo.db",
            "--store",
            ["ratings", "list", "--store", str(tmp / "typo.db")],
        ),
        (
            "cli",
            "ratings export --store typo.db",
            "--store",
            ["ratings", "export", "--store", str(tmp / "typo2.db"), "--out", str(tmp / "t.csv")],
        ),
        (
            "cli",
            "ratings export of a run that does not exist",
            "--run-id",
            [
                "ratings",
                "export",
                "--store",
                str(db),
                "--run-id",
                "nosuch",
                "--out",
                str(tmp / "nosuch.csv"),
            ],
        ),
        (
            "cli",
            "ratings export --out in a missing folder",
            "--out",
            ["ratings", "export", "--store", str(db), "--out", str(tmp / "no" / "x.csv")],
        ),
        (
            "cli",
            "ratings list --store a text file",
            "--store",
            ["ratings", "list", "--store", str(text)],
        ),
        ("cli", "ui --store typo.db", "--store", ["ui", "--store", str(tmp / "typo3.db")]),
        ("cli", "ui --port 99999", "--port", ["ui", "--store", str(db), "--port", "99999"]),
        ("cli", "ui --port -1", "--port", ["ui", "--store", str(db), "--port", "-1"]),
    ]


def classify(arg: str, call: Callable[[], Any]) -> tuple[str, str]:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = call()
    except ARLError as exc:
        msg = str(exc)
        return ("clear" if arg.lower() in msg.lower() else "vague"), f"{type(exc).__name__}: {msg}"
    except Exception as exc:  # noqa: BLE001 - what the probe is for
        return "raw", f"{type(exc).__name__}: {str(exc)[:160]}"
    if not _finite(result):
        return "silent", "accepted; non-finite result"
    return "silent", "accepted"


def classify_cli(arg: str, argv: list[str], tmp: Path) -> tuple[str, str]:
    import gc

    from arl_wrappers.cli import main

    gc.collect()  # close connections an earlier probe left to the garbage collector
    before = {p: p.stat().st_mtime_ns for p in tmp.rglob("*") if p.is_file()}
    out, err = io.StringIO(), io.StringIO()
    code: Any = 0
    tb = ""
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
        except BaseException:  # noqa: BLE001
            tb = traceback.format_exc()
            code = "traceback"
    after = {p: p.stat().st_mtime_ns for p in tmp.rglob("*") if p.is_file()}
    touched = sorted(str(p.relative_to(tmp)) for p in after if before.get(p) != after[p])
    text = err.getvalue().strip().splitlines()
    last = text[-1] if text else ""
    if tb:
        return "raw", tb.strip().splitlines()[-1][:160]
    if code in (0, None):
        return "silent", f"exit 0; files written: {touched}"
    if touched:
        return "raw", f"exit {code} but files written: {touched}"
    named = arg.lower() in err.getvalue().lower() or arg.lstrip("-").lower() in last.lower()
    return ("clear" if named else "vague"), f"exit {code}: {last[:160]}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None, help="write the per-probe table here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows: list[dict[str, str]] = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        probes = (
            model_probes(tmp)
            + oracle_probes()
            + store_probes(tmp)
            + learner_probes(tmp)
            + wrapper_probes()
        )
        for group, desc, arg, call in probes:
            verdict, detail = classify(arg, call)
            rows.append(
                {
                    "group": group,
                    "probe": desc,
                    "argument": arg,
                    "verdict": verdict,
                    "detail": detail,
                }
            )
        cli_tmp = tmp / "cli"
        cli_tmp.mkdir()
        os.environ.setdefault("ARL_PROBE", "1")
        for group, desc, arg, argv in cli_probes(cli_tmp):
            verdict, detail = classify_cli(arg, argv, cli_tmp)
            rows.append(
                {
                    "group": group,
                    "probe": desc,
                    "argument": arg,
                    "verdict": verdict,
                    "detail": detail,
                }
            )
    width = max(len(r["probe"]) for r in rows)
    for r in rows:
        print(f"{r['verdict']:7s} {r['group']:12s} {r['probe']:{width}s}  {r['detail'][:110]}")
    total = Counter(r["verdict"] for r in rows)
    print()
    groups = sorted({r["group"] for r in rows})
    print(
        f"{'group':12s} "
        + " ".join(f"{v:>7s}" for v in ("clear", "vague", "raw", "silent"))
        + "   total"
    )
    for g in groups:
        c = Counter(r["verdict"] for r in rows if r["group"] == g)
        print(
            f"{g:12s} "
            + " ".join(f"{c[v]:7d}" for v in ("clear", "vague", "raw", "silent"))
            + f"   {sum(c.values()):5d}"
        )
    print(
        f"{'all':12s} "
        + " ".join(f"{total[v]:7d}" for v in ("clear", "vague", "raw", "silent"))
        + f"   {len(rows):5d}"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
