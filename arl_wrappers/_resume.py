"""Loading stored answers into a learner's model: ``resume`` and ``seed_ratings``.

:class:`~arl_wrappers.learner.ActiveRewardLearner` calls :func:`load_runs` once, at
construction. The runs are loaded in the order a fresh run adds them — the
``seed_ratings`` runs first (a fresh learner loads them at start), then the learner's
own run (whose answers a fresh run adds as it asks them) — so the reference rater
(the first who rated) is the same after a resume. Every run is checked before the
model changes: unknown runs, answers of another outcome length (or, for a step model,
without step features) and answers the model already holds raise
:class:`~arl_wrappers.errors.ConfigurationError` and leave the model as it was.

The progress record also holds the *query state* of the learner's acquisition, pair
acquisition and oracle (their ``resume_state()``: random generators, Hedge's gains, a panel's
turn), under the keys ``acquisition/...``, ``pair_acquisition/...`` and ``oracle/...``
(:func:`query_state`); the model's own keys have no ``/``. :func:`load_runs` restores
it (:func:`restore_query_state`). The ``resume_state`` / ``load_resume_state`` methods are written
with the helpers of :mod:`arl_wrappers._state`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from arl_wrappers._state import nested_state, sub_state
from arl_wrappers.answers import RATER_KEYS
from arl_wrappers.errors import ARLError, ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.store import state_entry_problem

if TYPE_CHECKING:
    from arl_wrappers.learner import ActiveRewardLearner
    from arl_wrappers.store import ComparisonRecord, RatingRecord

__all__ = ["digest", "load_runs", "query_state", "restore_query_state"]

#: the key (under a part's prefix) naming the class whose state it is
_TYPE_KEY = "__type__"

logger = logging.getLogger("arl_wrappers.learner")


def digest(steps: Any) -> str:
    """A key of an episode's exact step features (shape and float64 bytes)."""
    arr = np.ascontiguousarray(np.asarray(steps, dtype=np.float64))
    return f"{arr.shape}:" + hashlib.sha1(arr.tobytes()).hexdigest()


@dataclass
class _RunAnswers:
    """One run's stored answers, checked, and the argument that asked for them."""

    run: str
    #: "resume" (the learner's own run) or "seed_ratings": what errors name
    name: str
    ratings: list[RatingRecord] = field(default_factory=list)
    comparisons: list[ComparisonRecord] = field(default_factory=list)
    #: the own run's progress record: (iterations begun, checked observation state,
    #: query state: the ``acquisition/...``, ``pair_acquisition/...``, ``oracle/...`` keys)
    progress: tuple[int, dict[str, np.ndarray], dict[str, np.ndarray]] | None = None


def load_runs(learner: ActiveRewardLearner, resume: bool, seed_runs: list[str]) -> None:
    """Load ``seed_runs``' answers, then the learner's own run's (``resume``).

    Ratings and comparisons of each run go to ``learner.model`` (one re-fit at the
    end); the own run's also set ``learner.total_queries``, the rated episode ids and
    ``learner.iteration`` (the highest stored ``metadata["iteration"]`` + 1, or
    more). Where the own run has a progress record (``RatingStore.progress``, written
    as each iteration ends), the model's observation statistics are replaced by the
    recorded ones (which include the seed runs' answers, as in the run that recorded
    them) and ``iteration`` is at least the iterations it finished; otherwise the
    statistics are those of the loaded answers. The record's query state, where it
    has one, is restored into the learner's acquisition, pair acquisition and oracle
    (:func:`restore_query_state`: a part it does not fit keeps its fresh state, with a
    ``RuntimeWarning``).

    Raises:
        ConfigurationError: (naming ``store``) there is no store; (``seed_ratings``)
            a run not in the store; (``resume`` for the own run, ``seed_ratings`` for
            the others) answers of another outcome length or step-feature length,
            answers without step features for a step model, ratings or
            comparisons the model already holds (they would count twice), or
            (``resume``) a progress record that does not fit the model. Raised
            before the model or the learner changes.
    """
    store = learner.store
    if store is None:
        raise ConfigurationError("store: resume/seed_ratings need a RatingStore")
    present = store.runs()
    unknown = [run for run in seed_runs if run not in present]
    if unknown:
        raise ConfigurationError(
            f"seed_ratings: no run {', '.join(map(repr, unknown))} in the rating store "
            f"{str(store.path)!r}; runs there: {present}"
        )
    runs: list[str] = []
    for run in [*seed_runs, *([learner.run_id] if resume else [])]:
        if run not in runs:  # the same run named twice is loaded once
            runs.append(run)
    batches = [_checked_run(learner, run, resume) for run in runs]
    _refuse_held(learner, batches)
    model = learner.model
    loaded = 0
    fitted: _Fit | None = None
    unfinished = False
    for batch in batches:
        recs = batch.comparisons
        if recs:
            xa, xb = _comparison_inputs(learner, recs)
            labels = np.array([r.label for r in recs])
            model.add_comparisons(xa, xb, labels, raters=[r.rater for r in recs])
        records = batch.ratings
        if records:
            x: Any
            if learner.per_step:
                x = [r.steps for r in records]
            else:
                x = np.stack([r.outcome for r in records])
            y = np.array([r.rating for r in records])
            model.add(x, y, raters=[r.rater for r in records])
        loaded += len(recs) + len(records)
        if batch.run == learner.run_id:
            for r in records:
                learner._rated_ids.setdefault(r.episode_id, set()).add(learner._key(r))
            learner.total_queries += len(recs) + len(records)
            last = _last_iteration(records, recs)
            if last is not None:
                learner.iteration = max(learner.iteration, last + 1)
            if batch.progress is not None:
                iterations, state, query = batch.progress
                model.load_observation_state(state)
                learner.iteration = max(learner.iteration, iterations)
                restore_query_state(learner, batch.run, query)
                fitted = fit_state(learner, query)
                unfinished = last is not None and last >= iterations
    if loaded:
        if fitted is not None:
            # the hyper-parameters the run had at its last finished iteration, where a
            # re-fit from the defaults could land elsewhere and change the questions;
            # answers of an unfinished iteration get their fit when it ends
            _apply_fit(model, fitted, learner.per_step)
            learner._fit_owed = unfinished
        else:
            model.fit()
        logger.info("loaded %d answers from %s (runs %s)", loaded, store.path, runs)


def _apply_fit(model: Any, fit: _Fit, per_step: bool) -> None:
    """Give ``model`` (its answers loaded) the recorded fit, as the stopped run had it."""
    kw = {"dtype": model.dtype, "device": model.device}
    model._refresh_transforms()  # without a recorded rating scale: the answers' own
    if fit.y is not None:  # the rating scale the fit was made in (frozen until a fit)
        model._y_mean, model._y_std = fit.y
    model._x_shift = torch.as_tensor(fit.x_shift, **kw)
    model._x_scale = torch.as_tensor(fit.x_scale, **kw)
    if per_step:  # the step model's construction, frozen until a fit
        model._inducing = None if fit.inducing is None else torch.as_tensor(fit.inducing, **kw)
    model._set_internal(fit.lengthscale, fit.outputscale, fit.noise, restore=True)
    if fit.raters is not None:
        # each recorded rater's parameters, by name; a rater first seen after the
        # record gets what the stopped run gave it: the likelihood's noise, no offset,
        # scale 1, the initial comparison noise
        default = model._new_rater(fit.noise)
        rp = {k: v.clone() for k, v in model._rp.items()}
        recorded = dict(fit.raters)
        for slot in range(len(model._rater_list)):
            row = recorded.get(slot, default)
            for j, key in enumerate(RATER_KEYS):
                rp[key][slot] = float(row[j])
        model._rp, model._mode = rp, None
    model._fitted = True
    model._cache = None


def _checked_run(learner: ActiveRewardLearner, run: str, resume: bool) -> _RunAnswers:
    """``run``'s answers, refused (naming ``resume``/``seed_ratings``) where they do
    not fit the model."""
    store = learner.store
    assert store is not None
    name = "resume" if resume and run == learner.run_id else "seed_ratings"
    batch = _RunAnswers(run, name, store.records(run))
    if hasattr(store, "comparisons"):
        batch.comparisons = store.comparisons(run)
    if name == "resume":
        batch.progress = _checked_progress(learner, run)
    if learner.per_step:
        _check_steps(learner, batch)
        return batch
    d = learner.model.outcome_dim
    for r in batch.ratings:
        if r.outcome_dim != d:
            raise ConfigurationError(
                f"{name}: run {run!r} holds outcomes of {r.outcome_dim} entries "
                f"(episode_id {r.episode_id!r}), but the model's outcome_dim is {d}"
            )
    for c in batch.comparisons:
        for ep_id, outcome in ((c.episode_a, c.outcome_a), (c.episode_b, c.outcome_b)):
            shape = np.shape(outcome)
            if shape != (d,):
                n = shape[-1] if shape else 0
                raise ConfigurationError(
                    f"{name}: run {run!r} holds a comparison with outcomes of {n} entries "
                    f"(episode {ep_id!r}, comparison id {c.id}), but the model's "
                    f"outcome_dim is {d}"
                )
    return batch


def _checked_progress(
    learner: ActiveRewardLearner, run: str
) -> tuple[int, dict[str, np.ndarray], dict[str, np.ndarray]] | None:
    """The own run's progress record — iterations, its model part (the keys without
    ``/``) checked against the model, its query part (unchecked: see
    :func:`restore_query_state`) — or None (no record, or a model without
    observation state)."""
    store, model = learner.store, learner.model
    progress = getattr(store, "progress", None)
    check = getattr(model, "check_observation_state", None)
    if progress is None or check is None:
        return None
    record = progress(run)
    if record is None:
        return None
    iterations, state = record
    observed = {key: value for key, value in state.items() if "/" not in key}
    query = {key: value for key, value in state.items() if "/" in key}
    try:
        return iterations, check(observed), query
    except (ShapeError, ValueRangeError) as exc:
        raise ConfigurationError(
            f"resume: the progress record of run {run!r} does not fit the model ({exc})"
        ) from None


def _check_steps(learner: ActiveRewardLearner, batch: _RunAnswers) -> None:
    """A step model is rebuilt from step features of the model's step_dim only."""
    p = learner.model.outcome_dim
    name, run = batch.name, batch.run
    items: list[tuple[str, Any]] = [
        (f"a rating (episode_id {r.episode_id!r})", r.steps) for r in batch.ratings
    ]
    for c in batch.comparisons:
        what = f"a comparison (episodes {c.episode_a!r}, {c.episode_b!r}, comparison id {c.id})"
        items += [(what, c.steps_a), (what, c.steps_b)]
    for what, steps in items:
        if steps is None:
            raise ConfigurationError(
                f"{name}: run {run!r} holds {what} without step features; a "
                "StepRewardModel cannot be rebuilt from outcomes"
            )
        if p is not None and steps.shape[1] != p:
            raise ConfigurationError(
                f"{name}: run {run!r} holds {what} with step features of {steps.shape[1]} "
                f"entries, but the model's step_dim is {p}"
            )


def _refuse_held(learner: ActiveRewardLearner, batches: list[_RunAnswers]) -> None:
    """Refuse runs whose ratings or comparisons the model already holds (e.g. a second
    learner resumed on the same model): loading them would count them twice."""
    held_ratings = _held_ratings(learner)
    held_comparisons = _held_comparisons(learner)
    fix = (
        "loading them again would count them twice. Build the learner on a fresh "
        "GPRewardModel (or pass resume=False / drop the run from seed_ratings)"
    )
    for batch in batches:
        records = batch.ratings
        dup = [r for r in records if (learner._key(r), r.rating) in held_ratings]
        if dup:
            raise ConfigurationError(
                f"{batch.name}: the model already holds {len(dup)} of the {len(records)} "
                f"ratings of run {batch.run!r} (e.g. episode_id {dup[0].episode_id!r}); {fix}"
            )
        recs = batch.comparisons
        dupc = [c for c in recs if _comparison_key(learner, c) in held_comparisons]
        if dupc:
            c = dupc[0]
            raise ConfigurationError(
                f"{batch.name}: the model already holds {len(dupc)} of the {len(recs)} "
                f"comparisons of run {batch.run!r} (e.g. episodes {c.episode_a!r}, "
                f"{c.episode_b!r}); {fix}"
            )


def _held_ratings(learner: ActiveRewardLearner) -> set[tuple[Any, float]]:
    """``(input key, rating)`` pairs of the model's training set, exact floats."""
    model = learner.model
    if not model.n_ratings:
        return set()
    y = model.train_ratings.detach().cpu().numpy().tolist()
    return set(zip(_input_keys(learner, model.train_outcomes), y, strict=True))


def _held_comparisons(learner: ActiveRewardLearner) -> set[tuple[Any, Any, float]]:
    """``(key a, key b, label)`` of the model's comparisons, exact floats."""
    model = learner.model
    if not getattr(model, "n_comparisons", 0):
        return set()
    ca, cb, labels = model.train_comparisons
    keys_a, keys_b = _input_keys(learner, ca), _input_keys(learner, cb)
    lab = labels.detach().cpu().numpy().tolist()
    return set(zip(keys_a, keys_b, lab, strict=True))


def _input_keys(learner: ActiveRewardLearner, inputs: Any) -> list[Any]:
    """The :meth:`ActiveRewardLearner._key` of each of the model's inputs."""
    if learner.per_step:
        return [digest(e.cpu().numpy()) for e in inputs.split()]
    return [tuple(row) for row in inputs.detach().cpu().numpy().tolist()]


def _comparison_key(learner: ActiveRewardLearner, c: ComparisonRecord) -> tuple[Any, Any, float]:
    if learner.per_step:
        return digest(c.steps_a), digest(c.steps_b), float(c.label)
    a = tuple(np.asarray(c.outcome_a, dtype=np.float64).tolist())
    b = tuple(np.asarray(c.outcome_b, dtype=np.float64).tolist())
    return a, b, float(c.label)


def _comparison_inputs(
    learner: ActiveRewardLearner, recs: list[ComparisonRecord]
) -> tuple[Any, Any]:
    if learner.per_step:
        return [r.steps_a for r in recs], [r.steps_b for r in recs]
    return np.stack([r.outcome_a for r in recs]), np.stack([r.outcome_b for r in recs])


#: the progress record's keys of the model's fitted hyper-parameters (internal units)
#: and of the outcome transforms they were fitted in
FIT_KEYS = ("fit/lengthscale", "fit/outputscale", "fit/noise", "fit/x_shift", "fit/x_scale")
#: a step model's keys besides: its inducing points ``(M, p)``, scaled (``(0, p)``:
#: exact), and the settings that chose them, ``[index in METHODS, n_inducing]``
INDUCING_KEY = "fit/inducing"
CONSTRUCTION_KEY = "fit/construction"

#: a model with several raters or comparisons: the raters' names (JSON text) and their
#: parameters ``(n, 4)``, the columns :data:`RATER_KEYS` (internal units)
RATERS_KEY = "fit/raters"
RATER_PARAMS_KEY = "fit/rater_params"
#: the largest noise a record may give a rater (internal units; the store's own bound)
_MAX_VALUE = 1e100

#: the rating scale the fit was made in, ``[ȳ, s_y]`` (absent in older records: the
#: scale is then recomputed from the answers)
Y_KEY = "fit/y"
#: the model settings the recorded numbers mean something under, ``[standardize,
#: scale_outcomes, aggregate]`` (aggregate: 0 "sum", 1 "mean", -1 none); a model of other
#: settings is re-fitted (absent in older records: not known to differ)
SETTINGS_KEY = "fit/settings"
_AGGREGATES = ("sum", "mean")


def _settings(model: Any) -> np.ndarray:
    aggregate = getattr(model, "aggregate", None)
    code = _AGGREGATES.index(aggregate) if aggregate in _AGGREGATES else -1
    return np.array([bool(model.standardize), bool(model.scale_outcomes), code], dtype=np.int64)


@dataclass
class _Fit:
    """A progress record's fit (internal units), checked against the model."""

    lengthscale: np.ndarray
    outputscale: float
    noise: float
    x_shift: np.ndarray
    x_scale: np.ndarray
    y: tuple[float, float] | None = None
    inducing: np.ndarray | None = None  # a step model's, None: exact
    raters: list[tuple[int, np.ndarray]] | None = None  # (slot, row) per recorded rater


def fit_record(learner: ActiveRewardLearner) -> dict[str, np.ndarray]:
    """The model's fitted hyper-parameters for the progress record (internal units,
    float64), a step model's inducing points and the raters' parameters (several
    raters or comparisons) too, or {} for a model not fitted or of a subclass."""
    model = learner.model
    if not fit_record_applies(learner) or not getattr(model, "_fitted", False):
        return {}
    ls, os_, noise = model._internal()
    values = (
        ls.detach().cpu().double().numpy(),
        np.array(os_),
        np.array(noise),
        model._x_shift.detach().cpu().double().numpy(),
        model._x_scale.detach().cpu().double().numpy(),
    )
    out = {key: np.asarray(v, dtype=np.float64) for key, v in zip(FIT_KEYS, values, strict=True)}
    out[Y_KEY] = np.array([model._y_mean, model._y_std], dtype=np.float64)
    out[SETTINGS_KEY] = _settings(model)
    if learner.per_step:
        z = model._inducing
        d = int(model.outcome_dim)
        out[INDUCING_KEY] = np.empty((0, d)) if z is None else z.detach().cpu().double().numpy()
        out[CONSTRUCTION_KEY] = _construction(model)
    if model._general():
        out[RATERS_KEY] = _text(json.dumps(list(model._rater_list)))
        out[RATER_PARAMS_KEY] = np.stack(
            [model._rp[key].detach().cpu().double().numpy() for key in RATER_KEYS], 1
        ).reshape(-1, len(RATER_KEYS))
    return out


def _construction(model: Any) -> np.ndarray:
    from arl_wrappers.reward_model import METHODS

    return np.array([METHODS.index(model.method), model.n_inducing], dtype=np.int64)


def fit_state(learner: ActiveRewardLearner, query: Mapping[str, np.ndarray]) -> _Fit | None:
    """The recorded hyper-parameters (:func:`fit_record`) of a progress record's keys,
    or None where there are none, they do not fit the model (another ``d``, values
    that are not finite and > 0, a model of other settings (``standardize``,
    ``scale_outcomes``, a step model's ``aggregate``), a step model's inducing points
    chosen under another ``method`` or ``n_inducing``), or the model is one
    :func:`fit_record` leaves out (it is then re-fitted from its defaults, as before
    such records)."""
    keys = (*FIT_KEYS, INDUCING_KEY, CONSTRUCTION_KEY) if learner.per_step else FIT_KEYS
    if not fit_record_applies(learner):
        return None
    if not all(key in query for key in keys):
        return None
    if SETTINGS_KEY in query and not np.array_equal(
        np.asarray(query[SETTINGS_KEY]).reshape(-1), _settings(learner.model)
    ):
        return None  # another standardize / scale_outcomes / aggregate: another meaning
    ls, os_, noise, shift, scale = (
        np.asarray(query[key], dtype=np.float64).reshape(-1) for key in FIT_KEYS
    )
    d = learner.model.outcome_dim
    if ls.shape not in ((d,), (1,)) or os_.size != 1 or noise.size != 1:
        return None
    if shift.shape != (d,) or scale.shape != (d,) or not np.isfinite(shift).all():
        return None
    positive = np.concatenate([ls, os_, noise, scale])
    if not np.isfinite(positive).all() or (positive <= 0).any():
        return None
    y = None
    if Y_KEY in query:
        ys = np.asarray(query[Y_KEY], dtype=np.float64).reshape(-1)
        if ys.shape != (2,) or not np.isfinite(ys).all() or ys[1] <= 0:
            return None
        y = (float(ys[0]), float(ys[1]))
    inducing = None
    if learner.per_step:
        model = learner.model
        z = np.asarray(query[INDUCING_KEY], dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != d or z.shape[0] > model.n_inducing:
            return None
        how = np.asarray(query[CONSTRUCTION_KEY])
        if how.shape != (2,) or not np.array_equal(how, _construction(model)):
            return None  # the model would choose its construction otherwise
        if not np.isfinite(z).all() or (model.method, len(z) > 0) in {
            ("exact", True),
            ("inducing", False),
        }:
            return None
        inducing = z if len(z) else None
    raters = None
    if learner.model._general():
        # a record without raters was made by one rater's ratings (the model became
        # several raters' or took comparisons after it): every rater then has the
        # parameters that run gave it, the defaults
        has = (RATERS_KEY in query, RATER_PARAMS_KEY in query)
        if has == (False, False):
            raters = []
        elif has == (True, True):
            raters = _rater_rows(learner.model, query)
        if raters is None:
            return None
    return _Fit(ls, float(os_[0]), float(noise[0]), shift, scale, y, inducing, raters)


def _rater_rows(model: Any, query: Mapping[str, np.ndarray]) -> list[tuple[int, np.ndarray]] | None:
    """``(slot, row)`` of each recorded rater in the model (rows of :data:`RATER_KEYS`),
    or None where the record does not fit it (no raters, names repeated or the model
    lacks, values outside the fit's bounds). Pooled raters share slot 0: the record's
    first row is its parameters."""
    from arl_wrappers.answers import _OFFSET_BOUND, _SCALE_BOUNDS

    try:
        names = json.loads(np.asarray(query[RATERS_KEY]).astype(np.uint8).tobytes())
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None
    rows = np.asarray(query[RATER_PARAMS_KEY], dtype=np.float64)
    if (
        not isinstance(names, list)
        or not names
        or not all(isinstance(n, str) for n in names)
        or len(set(names)) != len(names)
        or not set(names) <= set(model._rater_list)
        or rows.shape != (len(names), len(RATER_KEYS))
        or not np.isfinite(rows).all()
    ):
        return None
    noise, offset, scale, cnoise = rows.T
    floor = model.noise_floor * (1.0 - 1e-9)
    if (
        (noise < floor).any()
        or (noise > _MAX_VALUE).any()
        or (np.abs(offset) > _OFFSET_BOUND).any()
        or (scale < _SCALE_BOUNDS[0]).any()
        or (scale > _SCALE_BOUNDS[1]).any()
        or (cnoise <= 0).any()
        or (cnoise > _MAX_VALUE).any()
    ):
        return None
    if model.rater_model == "pooled":
        return [(0, rows[0])] if len(names) else []
    return [(model._rater_list.index(name), row) for name, row in zip(names, rows, strict=True)]


def fit_record_applies(learner: ActiveRewardLearner) -> bool:
    """Whether the model's hyper-parameters are what :func:`fit_record` keeps."""
    from arl_wrappers.reward_model import GPRewardModel
    from arl_wrappers.step_model import StepRewardModel

    model = learner.model
    # (a subclass may fit more than these)
    return type(model) is (StepRewardModel if learner.per_step else GPRewardModel)


def _last_iteration(ratings: list[RatingRecord], comparisons: list[ComparisonRecord]) -> int | None:
    """The highest ``metadata["iteration"]`` (an int >= 0) of the answers, or None."""
    values = [r.metadata.get("iteration") for r in ratings]
    values += [c.metadata.get("iteration") for c in comparisons]
    its = [v for v in values if isinstance(v, int) and not isinstance(v, bool) and v >= 0]
    return max(its, default=None)


# ------------------------------------------------------------------ query state


def _query_parts(learner: ActiveRewardLearner) -> list[tuple[str, Any, type]]:
    """``(key prefix, object, class whose state it is)`` of each part with a state."""
    return [
        ("acquisition", learner.acquisition, type(learner.acquisition)),
        ("pair_acquisition", learner.pair_acquisition, type(learner.pair_acquisition)),
        ("oracle", learner._oracle, type(learner.oracle)),
    ]


def _type_name(klass: type) -> str:
    return f"{klass.__module__}.{klass.__qualname__}"


def _text(name: str) -> np.ndarray:
    return np.frombuffer(name.encode("utf-8"), dtype=np.uint8).copy()


def query_state(learner: ActiveRewardLearner) -> dict[str, np.ndarray]:
    """The learner's query state for its progress record: each part's ``resume_state()``
    under ``<part>/`` (a part with an empty state adds nothing), with the part's
    class name (``<part>/__type__``, UTF-8 bytes). Read without drawing.

    A part whose state the store cannot keep (keys that are not identifiers, arrays
    that are not finite numbers: a user's own ``resume_state``) is left out with a
    ``RuntimeWarning``: the iteration's answers are already stored, and a resumed run
    then starts that part afresh.
    """
    out: dict[str, np.ndarray] = {}
    for prefix, part, klass in _query_parts(learner):
        state = nested_state(part, prefix)
        bad = [key for key, value in state.items() if state_entry_problem(key, value)]
        if bad:
            warnings.warn(
                f"resume_state: the {prefix} ({_type_name(klass)}) gave entries the "
                f"progress record cannot keep ({', '.join(map(repr, bad[:3]))}: expected "
                "identifier names and finite numeric arrays); its state is not recorded",
                RuntimeWarning,
                stacklevel=3,
            )
        elif state:
            out[f"{prefix}/{_TYPE_KEY}"] = _text(_type_name(klass))
            out.update(state)
    return out


def restore_query_state(
    learner: ActiveRewardLearner, run: str, state: Mapping[str, np.ndarray]
) -> None:
    """Restore the query state of a progress record (:func:`query_state`).

    A record without query state (written by an older version) changes nothing. A
    part whose recorded state does not fit it — another class, other keys, values
    its ``load_resume_state`` refuses — keeps its fresh state, with a ``RuntimeWarning``
    naming ``resume`` (the answers and the model are restored all the same; the
    questions may then differ from those of the run that never stopped). Keys of
    other prefixes (a later version's) are ignored.
    """
    if not state:
        logger.info("resume: run %r has no query state recorded (an older store)", run)
        return
    for prefix, part, klass in _query_parts(learner):
        recorded = sub_state(state, prefix)
        stored_type = recorded.pop(_TYPE_KEY, None)
        get = getattr(part, "resume_state", None)
        fresh = dict(get()) if callable(get) else {}
        if not recorded and not fresh:
            continue
        problem = None
        if stored_type is None or not recorded:
            problem = "no state of it"
        elif np.asarray(stored_type).tobytes() != _text(_type_name(klass)).tobytes():
            other = np.asarray(stored_type).astype(np.uint8).tobytes().decode("utf-8", "replace")
            problem = f"the state of a {other}"
        elif sorted(recorded) != sorted(fresh):
            problem = f"the keys {sorted(recorded)}, not {sorted(fresh)}"
        else:
            try:
                part.load_resume_state(recorded)
            except ARLError as exc:
                part.load_resume_state(fresh)  # a refused state changed nothing
                problem = str(exc)
        if problem is not None:
            warnings.warn(
                f"resume: the progress record of run {run!r} holds {problem} for the "
                f"{prefix} ({_type_name(klass)}); it keeps its fresh state (the answers "
                "and the model are restored, but the questions may differ from those "
                "of the run that never stopped)",
                RuntimeWarning,
                stacklevel=4,
            )
