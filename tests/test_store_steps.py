"""RatingStore keeps the per-step features of rated episodes (``steps`` table).

Round trip (bit-exact, ragged, several runs), the rating and its steps in one
transaction, older files without the table, corrupt steps rows, refused ``steps``
arguments, and a learner killed with SIGKILL right after a rating was stored whose
resumed StepRewardModel is rebuilt exactly from the stored steps.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import arl_wrappers as arl
from arl_wrappers.episode import Episode
from arl_wrappers.errors import ShapeError, StoreError, ValueRangeError
from arl_wrappers.step_model import StepRewardModel
from arl_wrappers.store import APPLICATION_ID, RatingRecord, RatingStore

pytestmark = pytest.mark.usefixtures("one_thread")

#: The schema as it was before the steps table (git show HEAD:arl_wrappers/store.py).
OLD_DDL = """
CREATE TABLE ratings (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id      TEXT    NOT NULL,
    episode_id  TEXT    NOT NULL,
    outcome     TEXT    NOT NULL,
    outcome_dim INTEGER NOT NULL,
    rating      REAL    NOT NULL,
    rater       TEXT    NOT NULL,
    time        REAL    NOT NULL,
    metadata    TEXT    NOT NULL
);
CREATE INDEX ratings_run ON ratings (run_id, id);
"""

STEPS_COLUMNS = [
    ("rating_id", "INTEGER", 0, 1),
    ("n_steps", "INTEGER", 1, 0),
    ("dim", "INTEGER", 1, 0),
    ("data", "BLOB", 1, 0),
]


def _raw(path: Path, *sql: str) -> None:
    conn = sqlite3.connect(path)
    try:
        for statement in sql:
            conn.execute(statement)
        conn.commit()
    finally:
        conn.close()


def _count(path: Path, table: str) -> int:
    conn = sqlite3.connect(path)
    try:
        return int(conn.execute(f"SELECT count(*) FROM {table}").fetchone()[0])
    finally:
        conn.close()


def _tables(path: Path) -> set[str]:
    conn = sqlite3.connect(path)
    try:
        rows = conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'").fetchall()
    finally:
        conn.close()
    return {r[0] for r in rows}


def _bits(a: np.ndarray) -> bytes:
    """The exact float64 bit patterns of ``a`` (distinguishes -0.0 from 0.0)."""
    assert a.dtype == np.float64
    return np.ascontiguousarray(a).tobytes()


def _make_old_store(path: Path) -> None:
    """A version-1 file as the store wrote it before the steps table existed."""
    conn = sqlite3.connect(path, isolation_level=None)
    try:
        conn.execute("PRAGMA journal_mode = WAL")
        conn.execute("BEGIN")
        for statement in OLD_DDL.split(";"):
            if statement.strip():
                conn.execute(statement)
        conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        conn.execute("PRAGMA user_version = 1")
        for i, run in enumerate(["old", "old", "other"]):
            conn.execute(
                "INSERT INTO ratings (run_id, episode_id, outcome, outcome_dim, rating, rater, "
                "time, metadata) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (run, f"ep-{i}", json.dumps([i, -i / 3]), 2, 1.5 * i, "alice", 100.0 + i, "{}"),
            )
        conn.execute("COMMIT")
    finally:
        conn.close()


# ------------------------------------------------------------------ round trip
def test_steps_round_trip_bit_identical_ragged_several_runs(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    rng = np.random.default_rng(0)
    # -0, subnormal, huge (1e100: the largest |value| the store keeps, MAX_ABS)
    special = np.array([[0.0, -0.0, 5e-324], [1e100, -1e-300, np.pi]])
    episodes = {
        "a": [special, rng.normal(size=(1, 3)), rng.normal(size=(7, 3)) * 1e6],
        "b": [rng.normal(size=(4, 1)), rng.normal(size=(2, 1))],
    }
    returned: dict[str, list[RatingRecord]] = {}
    for run, steps_list in episodes.items():
        with RatingStore(path, run_id=run) as store:
            returned[run] = []
            for i, steps in enumerate(steps_list):
                if i % 2:  # through add_episode: Episode.steps travels automatically
                    ep = Episode(outcome=steps.mean(0), steps=steps, episode_id=f"{run}{i}")
                    rec = store.add_episode(ep, float(i), rater="t")
                else:
                    rec = store.add(steps.sum(0), float(i), episode_id=f"{run}{i}", steps=steps)
                assert rec.steps is not None and _bits(rec.steps) == _bits(steps)
                assert not rec.steps.flags.writeable
                assert not np.shares_memory(rec.steps, steps)  # a copy, not the caller's
                returned[run].append(rec)
            # a rating without steps may share a run with rated step features
            returned[run].append(store.add(steps_list[0][0], 9.0, episode_id=f"{run}-plain"))

    with RatingStore(path, run_id="a") as store:  # reopened: read back from disk
        for run, steps_list in episodes.items():
            recs = store.records(run)
            assert recs == returned[run]  # __eq__ compares steps too
            assert [r.episode_id for r in recs] == [f"{run}{i}" for i in range(len(steps_list))] + [
                f"{run}-plain"
            ]
            for rec, steps in zip(recs, steps_list, strict=False):
                assert rec.steps is not None
                assert rec.steps.dtype == np.float64 and rec.steps.shape == steps.shape
                assert _bits(rec.steps) == _bits(steps)
                assert not rec.steps.flags.writeable
            assert recs[-1].steps is None
        everything = store.records("all")
        assert everything == returned["a"] + returned["b"]
        # load() still gives the outcomes only
        x, y = store.load("a")
        assert x.shape == (4, 3) and y.tolist() == [0.0, 1.0, 2.0, 9.0]
    assert _count(path, "steps") == 5 and _count(path, "ratings") == 7


def test_steps_given_as_lists_or_ints_are_stored_as_float64(tmp_path: Path) -> None:
    with RatingStore(tmp_path / "s.db") as store:
        rec = store.add([1.0], 2.0, episode_id="e", steps=[[1, 2], [3, 4]])
        (back,) = store.records()
    assert back.steps is not None and back.steps.dtype == np.float64
    np.testing.assert_array_equal(back.steps, [[1.0, 2.0], [3.0, 4.0]])
    assert back == rec


def test_record_equality_includes_steps() -> None:
    base: dict[str, Any] = {
        "id": 1,
        "run_id": "r",
        "episode_id": "e",
        "outcome": np.array([1.0]),
        "rating": 1.0,
        "rater": "t",
        "time": 0.0,
    }
    a = RatingRecord(**base, steps=np.array([[1.0, 2.0]]))
    assert a == RatingRecord(**base, steps=np.array([[1.0, 2.0]]))
    assert a != RatingRecord(**base, steps=np.array([[1.0, 2.5]]))
    assert a != RatingRecord(**base, steps=np.array([[1.0], [2.0]]))  # same values, other shape
    assert a != RatingRecord(**base)
    assert RatingRecord(**base) != a
    assert RatingRecord(**base) == RatingRecord(**base, steps=None)


def test_export_csv_format_is_unchanged_by_steps(tmp_path: Path) -> None:
    with RatingStore(tmp_path / "s.db") as store:
        store.add([1.0, 2.0], 3.0, episode_id="e", steps=np.ones((3, 2)))
        store.add([1.0, 2.0], 4.0, episode_id="f")
        assert store.export_csv(tmp_path / "out.csv") == 2
    header = (tmp_path / "out.csv").read_text(encoding="utf-8").splitlines()[0]
    assert header == "id,run_id,episode_id,rating,rater,time,o_0,o_1,metadata"


# ------------------------------------------------------------------ atomicity
def test_a_failing_steps_insert_rolls_the_rating_back(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    RatingStore(path).close()
    # a real SQL failure of the second INSERT, after the rating row was inserted
    _raw(
        path,
        "CREATE TRIGGER fail_steps BEFORE INSERT ON steps BEGIN SELECT RAISE(ABORT, 'boom'); END",
    )
    with RatingStore(path) as store:
        with pytest.raises(StoreError, match=r"^path: cannot write to .*s\.db.*boom"):
            store.add([1.0], 2.0, episode_id="e", steps=np.ones((2, 1)))
        assert len(store) == 0 and store.records() == []
        assert not store._conn.in_transaction  # type: ignore[union-attr]
    assert _count(path, "ratings") == 0 and _count(path, "steps") == 0
    _raw(path, "DROP TRIGGER fail_steps")
    with RatingStore(path) as store:  # the store works on afterwards
        rec = store.add([1.0], 2.0, episode_id="e", steps=np.ones((2, 1)))
        assert store.records() == [rec]


class _InterruptAtSteps:
    """A connection stand-in that raises KeyboardInterrupt at the steps INSERT."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn
        self.rating_inserted = False

    def execute(self, sql: str, *args: Any) -> Any:
        if sql.startswith("INSERT INTO steps"):
            raise KeyboardInterrupt
        cur = self.conn.execute(sql, *args)
        if sql.startswith("INSERT INTO ratings"):
            self.rating_inserted = True
        return cur

    @property
    def in_transaction(self) -> bool:
        return self.conn.in_transaction

    def close(self) -> None:
        self.conn.close()


def test_an_interrupt_between_the_two_inserts_stores_neither(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    with RatingStore(path) as store:
        store.add([0.0], 1.0, episode_id="before", steps=np.zeros((1, 1)))
        real = store._conn
        assert real is not None
        proxy = _InterruptAtSteps(real)
        store._conn = proxy  # type: ignore[assignment]
        with pytest.raises(KeyboardInterrupt):
            store.add([1.0], 2.0, episode_id="e", steps=np.ones((2, 1)))
        assert proxy.rating_inserted  # the failure came between the two inserts
        assert not real.in_transaction
        store._conn = real
        assert [r.episode_id for r in store.records()] == ["before"]
    # seen from a fresh connection, too: neither the rating nor its steps
    assert _count(path, "ratings") == 1 and _count(path, "steps") == 1


# ------------------------------------------------------------------ older files
def test_an_old_format_store_opens_gains_the_table_and_keeps_working(tmp_path: Path) -> None:
    path = tmp_path / "old.db"
    _make_old_store(path)
    assert "steps" not in _tables(path)
    with RatingStore(path, run_id="old") as store:
        old = store.records()
        assert [(r.episode_id, r.rating, r.steps) for r in old] == [
            ("ep-0", 0.0, None),
            ("ep-1", 1.5, None),
        ]
        assert [r.steps for r in store.records("all")] == [None, None, None]
        new = store.add([9.0, 9.0], 5.0, episode_id="new", steps=np.arange(6.0).reshape(3, 2))
    conn = sqlite3.connect(path)
    try:
        cols = [
            (str(name), str(kind).upper(), int(notnull), int(pk))
            for _, name, kind, notnull, _, pk in conn.execute("PRAGMA table_info(steps)")
        ]
        assert cols == STEPS_COLUMNS
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 1  # additive: no bump
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        conn.close()
    with RatingStore(path, run_id="old") as store:  # reopened: nothing changes twice
        assert store.records() == [*old, new]
        assert store.records()[-1].steps is not None
    assert _count(path, "steps") == 1


def test_a_read_only_old_store_reads_without_steps(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "old.db"
    _make_old_store(path)
    real_connect = sqlite3.connect

    def read_only(database: str, *args: Any, **kwargs: Any) -> sqlite3.Connection:
        # the tests run as root (chmod cannot stop writes): SQLite's read-only mode
        return real_connect(f"file:{database}?mode=ro", *args, uri=True, **kwargs)

    monkeypatch.setattr(sqlite3, "connect", read_only)
    with RatingStore(path, run_id="old") as store:
        assert [r.steps for r in store.records()] == [None, None]
        assert store.step_dim is None
        with pytest.raises(StoreError, match=r"^path: cannot write step features .*read-only"):
            store.add([1.0, 2.0], 1.0, episode_id="x", steps=np.ones((1, 1)))
        assert store.export_csv(tmp_path / "out.csv") == 2
    monkeypatch.undo()
    assert "steps" not in _tables(path) and _count(path, "ratings") == 3


def test_a_steps_table_of_another_schema_is_refused_on_open(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    RatingStore(path).close()
    _raw(path, "DROP TABLE steps", "CREATE TABLE steps (rating_id INTEGER, blob TEXT)")
    with pytest.raises(StoreError, match=r"^path: .*s\.db.*'steps' table does not match"):
        RatingStore(path)


# ------------------------------------------------------------------ corrupt rows
CORRUPT = [
    ("data = zeroblob(24)", "steps data has 24 bytes, expected 32"),
    ("data = X''", "steps data has 0 bytes, expected 32"),
    ("n_steps = 3", "steps data has 32 bytes, expected 48 for n_steps 3 x dim 2"),
    ("dim = 1", "steps data has 32 bytes, expected 16 for n_steps 2 x dim 1"),
    ("dim = 0", "steps dim is 0, expected an int >= 1"),
    ("n_steps = 'x'", "steps n_steps is 'x', expected an int >= 1"),
    ("data = 'text'", "steps data is a str, expected a BLOB"),
    (f"data = X'{np.array([1.0, np.nan, 2.0, 3.0]).tobytes().hex()}'", "NaN/inf"),
    (f"data = X'{np.array([1.0, 2.0, -np.inf, 3.0]).tobytes().hex()}'", "NaN/inf"),
]


@pytest.mark.parametrize(("assignment", "why"), CORRUPT)
def test_corrupt_steps_rows_raise_store_error_naming_the_row(
    tmp_path: Path, assignment: str, why: str
) -> None:
    path = tmp_path / "s.db"
    with RatingStore(path, run_id="r") as store:
        store.add([0.5], 1.0, episode_id="fine", steps=np.ones((1, 2)))
        store.add([0.5], 7.0, episode_id="ep-a", steps=np.ones((2, 2)))
    _raw(path, f"UPDATE steps SET {assignment} WHERE rating_id = 2")
    row = r"^path: .*s\.db.* row id 2 \(episode_id 'ep-a', run_id 'r'\): "
    with RatingStore(path, run_id="r") as store:
        with pytest.raises(StoreError, match=row + ".*" + re.escape(why)):
            store.records()
        with pytest.raises(StoreError, match=row):
            store.records("all")
        # the CSV holds no step features, so the export does not read them: a damaged
        # steps row does not keep the ratings from being exported
        assert store.export_csv(tmp_path / "out.csv") == 2
        assert [r.steps for r in store.records(with_steps=False)] == [None, None]
        x, y = store.load()  # load() reads the outcomes only
        assert y.tolist() == [1.0, 7.0]


def test_a_corrupt_steps_dim_fails_cleanly_on_add(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    with RatingStore(path, run_id="r") as store:
        store.add([0.5], 1.0, episode_id="ep-a", steps=np.ones((1, 2)))
    _raw(path, "UPDATE steps SET dim = 'x'")
    with RatingStore(path, run_id="r") as store:
        with pytest.raises(StoreError, match=r"row id 1 \(episode_id 'ep-a'.*steps dim is 'x'"):
            store.add([0.5], 2.0, episode_id="b", steps=np.ones((1, 2)))
        with pytest.raises(StoreError, match=r"row id 1 \(episode_id 'ep-a'.*steps dim is 'x'"):
            _ = store.step_dim
        assert len(store) == 1
        store.add([0.5], 2.0, episode_id="c")  # a rating without steps does not look
    assert _count(path, "steps") == 1


# ------------------------------------------------------------------ bad arguments
BAD_STEPS = [
    ([[1.0, float("nan")]], ValueRangeError),
    (np.array([[np.inf]]), ValueRangeError),
    (np.zeros((0, 2)), ShapeError),
    (np.zeros((2, 0)), ShapeError),
    (np.zeros(3), ShapeError),
    (np.zeros((2, 2, 2)), ShapeError),
    (5.0, ShapeError),
    ("abc", ValueRangeError),
    ([[1.0, 2.0], [3.0]], ValueRangeError),
    ([[object()]], ValueRangeError),
]


@pytest.mark.parametrize(("steps", "error"), BAD_STEPS)
def test_add_refuses_bad_steps_naming_steps_before_storing(
    tmp_path: Path, steps: Any, error: type[Exception]
) -> None:
    path = tmp_path / "s.db"
    with RatingStore(path) as store:
        with pytest.raises(error, match="^steps:"):
            store.add([1.0], 2.0, episode_id="e", steps=steps)
        ep = Episode(outcome=[1.0], episode_id="e", steps=np.ones((1, 1)))
        ep.steps = steps  # dataclasses are not frozen: changed after construction
        with pytest.raises(error, match="^steps:"):
            store.add_episode(ep, 2.0)
        assert len(store) == 0
    assert _count(path, "ratings") == 0 and _count(path, "steps") == 0


def test_the_step_dim_is_fixed_per_run(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    with RatingStore(path, run_id="r") as store:
        store.add([1.0], 1.0, episode_id="plain")  # no steps: does not fix p
        assert store.step_dim is None
        store.add([1.0], 1.0, episode_id="a", steps=np.ones((2, 3)))
        assert store.step_dim == 3
        with pytest.raises(ShapeError, match=r"^steps: expected step features of 3 entries.*'r'"):
            store.add([1.0], 1.0, episode_id="b", steps=np.ones((2, 2)))
        store.add([1.0], 1.0, episode_id="c", steps=np.ones((5, 3)))  # other T: fine
        assert len(store) == 3
    with RatingStore(path, run_id="other") as store:  # another run has its own p
        assert store.step_dim is None
        store.add([1.0], 1.0, episode_id="a", steps=np.ones((2, 2)))
        assert store.step_dim == 2
    assert _count(path, "steps") == 3


def test_outcome_dim_none_takes_step_episodes_with_a_consistent_summary(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    rng = np.random.default_rng(1)
    with RatingStore(path, run_id="r", outcome_dim=None) as store:
        # a summary vector of its own length (here 5), unrelated to p = 2
        for i, t in enumerate([1, 4, 2]):
            steps = rng.normal(size=(t, 2))
            summary = np.concatenate([steps.mean(0), steps.std(0), [t]])
            store.add_episode(Episode(outcome=summary, steps=steps, episode_id=f"e{i}"), 1.0)
        assert store.outcome_dim == 5
        with pytest.raises(ShapeError, match="^outcome: expected 5 entries"):
            store.add_episode(Episode(outcome=[1.0], steps=np.ones((1, 2)), episode_id="x"), 1.0)
        assert len(store) == 3
    with RatingStore(path, run_id="r2") as store:  # another run: another summary length
        store.add_episode(Episode(outcome=[1.0], steps=np.ones((1, 2)), episode_id="y"), 1.0)
        assert store.outcome_dim == 1


# ------------------------------------------------------------------ kill -9, resume
CHILD = textwrap.dedent(
    """
    import json
    import os
    import signal
    import sys

    import numpy as np
    import torch

    torch.set_num_threads(1)

    import arl_wrappers as arl
    from arl_wrappers.acquisition import PI
    from arl_wrappers.step_model import StepRewardModel

    path, log_path, kill_at = sys.argv[1], sys.argv[2], int(sys.argv[3])
    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=0.1, seed=0)
    learner = arl.ActiveRewardLearner(
        StepRewardModel(seed=0),
        oracle,
        acquisition=PI(threshold=None),
        sparse=False,  # rate every unrated candidate: several ratings per iteration
        store=path,
        run_id="r",
    )
    store = learner.store
    add_episode = store.add_episode
    stored = 0


    def add_then_die(episode, rating, **kwargs):
        # the learner stores a rating before its model sees it: die in between
        global stored
        record = add_episode(episode, rating, **kwargs)
        stored += 1
        if stored == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        return record


    store.add_episode = add_then_die
    rng = np.random.default_rng(7)
    for it in range(4):
        episodes = []
        for j in range(4):
            steps = rng.normal(size=(int(rng.integers(1, 6)), 2))
            episodes.append(
                arl.Episode(
                    outcome=steps.mean(0),
                    steps=steps,
                    true_return=float(steps.sum()),
                    episode_id=f"it{it}-{j}",
                )
            )
        with open(log_path, "a", encoding="utf-8") as fh:
            for ep in episodes:
                fh.write(json.dumps({"id": ep.episode_id, "steps": ep.steps.tolist()}) + "\\n")
        learner.update(episodes)
    print("the kill was never reached; ratings stored:", stored)
    sys.exit(3)
    """
)


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL is POSIX")
def test_a_step_learner_killed_after_storing_a_rating_resumes_exactly(tmp_path: Path) -> None:
    path = tmp_path / "steps.db"
    log = tmp_path / "episodes.jsonl"
    script = tmp_path / "child.py"
    script.write_text(CHILD, encoding="utf-8")
    kill_at = 11  # the 3rd rating of the 3rd iteration (4 per iteration, after 2 refits)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(script), str(path), str(log), str(kill_at)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stdout + proc.stderr

    generated = {}
    for line in log.read_text(encoding="utf-8").splitlines():
        item = json.loads(line)
        generated[item["id"]] = np.array(item["steps"], dtype=np.float64)  # repr: exact

    with RatingStore(path, run_id="r") as store:
        records = store.records()
    assert len(records) == kill_at  # the last one was stored, then the process died
    assert {r.episode_id for r in records} <= set(generated)
    lengths = set()
    for r in records:
        assert r.steps is not None
        assert _bits(r.steps) == _bits(generated[r.episode_id])
        assert _bits(r.outcome) == _bits(generated[r.episode_id].mean(0))
        lengths.add(r.steps.shape[0])
    assert len(lengths) > 1  # ragged episodes

    oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=0.1, seed=0)
    resumed = arl.ActiveRewardLearner(
        StepRewardModel(seed=0), oracle, store=path, run_id="r", resume=True
    )
    try:
        model = resumed.model
        assert resumed.total_queries == kill_at and model.n_ratings == kill_at
        train = model.train_outcomes.split()
        assert len(train) == kill_at
        for block, r in zip(train, records, strict=True):
            assert r.steps is not None
            assert _bits(block.detach().cpu().numpy()) == _bits(r.steps)
        assert model.train_ratings.detach().cpu().numpy().tolist() == [r.rating for r in records]

        # the reference: the killed run's model after the iterations it finished (0
        # and 1; their progress record restores these statistics, unrated steps too,
        # and iteration 1's fit: hyper-parameters, transforms, inducing points), with
        # the answers of the unfinished iteration 2 added without a fit (owed to its end)
        fresh = StepRewardModel(seed=0)
        for it in ("it0", "it1"):
            fresh.observe([v for k, v in generated.items() if k.startswith(f"{it}-")])
        assert model.n_observed == fresh.n_observed
        assert fresh.n_observed == sum(len(v) for k, v in generated.items() if k < "it2")
        assert resumed.iteration == 3  # after the interrupted iteration 2's stored answers
        ratings = np.array([r.rating for r in records])
        fresh.add([r.steps for r in records], ratings, observe=False)
        with RatingStore(path, run_id="r") as store:
            progress = store.progress()
        assert progress is not None and progress[0] == 2
        fit = progress[1]
        fresh._refresh_transforms()
        fresh._y_mean, fresh._y_std = (float(v) for v in fit["fit/y"])  # the fit's scale
        fresh._x_shift = torch.as_tensor(fit["fit/x_shift"], dtype=torch.float64)
        fresh._x_scale = torch.as_tensor(fit["fit/x_scale"], dtype=torch.float64)
        z = fit["fit/inducing"]
        fresh._inducing = torch.as_tensor(z, dtype=torch.float64) if len(z) else None
        fresh._set_internal(
            torch.as_tensor(fit["fit/lengthscale"], dtype=torch.float64),
            float(fit["fit/outputscale"]),
            float(fit["fit/noise"]),
        )
        fresh._fitted, fresh._cache = True, None
        assert resumed._fit_owed
        np.testing.assert_allclose(model.lengthscale, fresh.lengthscale, rtol=1e-12)
        rng = np.random.default_rng(99)
        test = [rng.normal(size=(t, 2)) for t in (1, 3, 6, 2)]
        mean, std = model.predict(test)
        fresh_mean, fresh_std = fresh.predict(test)
        np.testing.assert_allclose(mean.numpy(), fresh_mean.numpy(), rtol=0, atol=1e-10)
        np.testing.assert_allclose(std.numpy(), fresh_std.numpy(), rtol=0, atol=1e-10)
        assert float(std.min()) > 0
    finally:
        resumed.store.close()  # type: ignore[union-attr]
