"""A tuning run's identity and its checkpoint file: what a run depends on, saved, loaded and checked."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from .. import io
from ..params import ANTI_ROLL_FIELDS, VehicleParams
from .problem import LossWeights, TuningProblem, flat_names

__all__ = ["digest", "weights_identity", "run_identity", "identity_differences", "save_checkpoint",
           "load_checkpoint", "parameter_columns", "history_rows"]

def digest(tree) -> str:
    """A digest of a pytree: its structure (static fields included) and every leaf's shape, dtype and bytes.

    A :class:`~jaxsusp.VehicleParams` without anti-roll bars (both 0) is digested as the car was before
    the bars' fields existed (:func:`_as_before_anti_roll_bars`), so that the checkpoints and Pareto
    points written then still resume.

    Args:
        tree: any pytree of arrays.

    Returns:
        16 hexadecimal characters.
    """
    tree = _as_before_anti_roll_bars(tree)
    h = hashlib.sha256(str(jax.tree_util.tree_structure(tree)).encode())
    for leaf in jax.tree_util.tree_leaves(tree):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.shape}{a.dtype}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


@functools.cache
def _car_before_anti_roll_bars() -> type:
    """A pytree class with :class:`~jaxsusp.VehicleParams`' name and fields but the anti-roll bars', whose
    tree structure prints as the car's did before the bars (the digest hashes that text)."""
    fields = dataclasses.fields(VehicleParams)
    data = [f.name for f in fields if not f.metadata.get("static") and f.name not in ANTI_ROLL_FIELDS]
    meta = [f.name for f in fields if f.metadata.get("static")]
    cls = dataclasses.make_dataclass("VehicleParams", data + meta, frozen=True)
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


def _as_before_anti_roll_bars(tree):
    """``tree`` with each car whose anti-roll bars are 0 (concrete) as :func:`_car_before_anti_roll_bars`."""
    def plain(x):
        if not isinstance(x, VehicleParams):
            return x
        bars = [getattr(x, n) for n in ANTI_ROLL_FIELDS]
        if any(isinstance(b, jax.core.Tracer) or np.any(np.asarray(b) != 0) for b in bars):
            return x
        return _car_before_anti_roll_bars()(**{f.name: getattr(x, f.name) for f in dataclasses.fields(x)
                                               if f.name not in ANTI_ROLL_FIELDS})
    return jax.tree_util.tree_map(plain, tree, is_leaf=lambda x: isinstance(x, VehicleParams))


#: what each component of a checkpoint's identity is, for the message that refuses another run's
_IDENTITY_DOC = {"start": "start controller and vehicle (digest of their values: [controller], the car)",
                 "optimizer": "optimiser", "state": "optimiser state", "names": "tuned parameters", "n_val": "validation roads",
                 "weights": "loss weights and limits", "variants": "plant variants ([variants])"}


#: LossWeights' fields before the force-rate term; identities of weights with that term at its
#: defaults are written as before it existed, so those runs' checkpoints still resume
_WEIGHTS_V1 = 9


def weights_identity(w: LossWeights) -> tuple:
    """The loss weights as they enter a checkpoint's or Pareto point's identity.

    ``dataclasses.astuple(w)``, without the appended fields where they hold their defaults: the field
    order is part of the identity, keep it.

    Args:
        w: the loss weights and limits.

    Returns:
        The tuple of field values.
    """
    t, default = dataclasses.astuple(w), dataclasses.astuple(LossWeights())
    return t[:_WEIGHTS_V1] if t[_WEIGHTS_V1:] == default[_WEIGHTS_V1:] else t


def run_identity(problem: TuningProblem, settings: dict) -> dict:
    """Everything a tuning run's steps depend on: a checkpoint resumes only into an equal one.

    The problem (its start values as a :func:`digest`), the loss weights as :func:`weights_identity`,
    and the optimiser ``settings``.

    Args:
        problem: the tuning problem.
        settings: learning rate, clipping and gradient mode (:attr:`~jaxsusp.tuning.tuner.Tuner.settings`).

    Returns:
        A JSON-able dict.
    """
    p = problem
    num = lambda v: v if isinstance(v, str) else float(v)  # noqa: E731  (2 and 2.0 are one setting)
    return dict(family=p.family, names=list(p.names), road_class=num(p.road_class),
                speeds=[float(s) for s in p.speeds], duration=float(p.duration), dt=float(p.dt),
                batch=int(p.batch), n_val=int(p.n_val), seed=int(p.seed), weights=str(weights_identity(p.weights)),
                warmup=float(p.warmup), checkpoint_every=int(p.checkpoint_every), truncate=bool(p.truncate),
                fixed_roads=bool(p.fixed_roads), start=digest((p.base_vehicle, p.base_controller)),
                # absent without variants: the checkpoints written before robust tuning still resume
                **({"variants": [[k, [float(v) for v in vals]] for k, vals in p.variants]} if p.variants else {}),
                **settings)


def identity_differences(found: str, wanted: str) -> list[str] | None:
    """What differs between two checkpoint identities, one line each.

    Args:
        found: the identity in the file (JSON text).
        wanted: this run's identity (JSON text).

    Returns:
        The differences, or None where ``found`` is of the format before the identity recorded start
        values, warmup, chunking and optimiser.
    """
    try:
        f = json.loads(found)
    except ValueError:
        return None
    if not isinstance(f, dict):
        return None
    w = json.loads(wanted)
    return [f"{_IDENTITY_DOC.get(k, k)}: {f.get(k, 'not recorded')} there, {w.get(k, 'not recorded')} here"
            for k in sorted(set(f) | set(w)) if f.get(k) != w.get(k)]


def parameter_columns(raw: dict) -> list[str]:
    """The tuned parameters' scalars as history.csv names them (:func:`~jaxsusp.tuning.problem.flat_names`).

    Args:
        raw: the raw variables, ``{name: array}`` of each tuned parameter's shape, in the problem's order.

    Returns:
        The flat names, in order.
    """
    return [c for name, v in raw.items() for c in flat_names(name, np.shape(v))]


def history_rows(state) -> dict:
    """The history of a tuning state as the columns of ``history.csv``.

    Args:
        state: a state with ``raw`` and ``history`` (:func:`load_checkpoint`, :meth:`Tuner.step`).

    Returns:
        ``{column: values}``: ``step``, ``train_loss``, ``val_loss`` (None where the step was not
        validated), then each tuned scalar after the step (None where the history does not record it).
    """
    hist, columns = state["history"], parameter_columns(state["raw"])
    out = dict(step=[h["step"] for h in hist], train_loss=[h["train"] for h in hist],
               val_loss=[h.get("val") for h in hist])
    out.update({c: [h.get("params", {}).get(c) for h in hist] for c in columns})
    return out


def save_checkpoint(path, state):
    """Write a tuning state as a checksummed plain ``.npz`` (no pickle), atomically.

    Args:
        path: the checkpoint file.
        state: the state of :meth:`Tuner.init` / :meth:`Tuner.step`: raw parameters, optimiser state,
            step, history (each row's ``params``, the tuned scalars after its step, saved as
            ``history_params``; NaN where a row has none), identity and the gradient mode chosen
            (``mode``: a dict with ``mode``, ``timings`` and ``note``, or None before it is chosen).
    """
    leaves = jax.tree_util.tree_leaves(state["opt_state"])
    arrays = {f"raw/{k}": np.asarray(v) for k, v in state["raw"].items()}
    arrays.update({f"opt/{i:04d}": np.asarray(v) for i, v in enumerate(leaves)})
    hist = state["history"]
    arrays["step"] = np.asarray(state["step"])
    arrays["identity"] = np.frombuffer(state.get("identity", "").encode(), dtype=np.uint8)
    arrays["history"] = np.asarray([[h["step"], h["train"], h.get("val", np.nan)] for h in hist], float).reshape(-1, 3)
    columns = parameter_columns(state["raw"])
    arrays["history_params"] = np.asarray([[h.get("params", {}).get(c, np.nan) for c in columns] for h in hist],
                                          float).reshape(-1, len(columns))
    if state.get("mode"):
        arrays["mode"] = np.frombuffer(json.dumps(state["mode"], sort_keys=True).encode(), dtype=np.uint8)
    io.save_npz_atomic(path, arrays)


#: what to do with a checkpoint that cannot be resumed
_CHECKPOINT_FIX = "delete it to start this run again from step 0, or use a fresh --out directory"


def _text_array(z: dict, key: str, broken) -> str:
    """The UTF-8 text stored as the uint8 array ``z[key]``."""
    a = z[key]
    if a.dtype != np.uint8 or a.ndim != 1:
        raise broken(f"its {key!r} array is {a.dtype}{list(a.shape)}, not the uint8 text of a checkpoint")
    try:
        return bytes(a).decode()
    except UnicodeDecodeError:
        raise broken(f"its {key!r} array is not UTF-8 text") from None


def _check_mode_record(text: str, settings_mode, broken) -> dict:
    """The gradient-mode record of a checkpoint, checked against the run's ``mode`` setting."""
    try:
        rec = json.loads(text)
    except ValueError:
        rec = None
    if not (isinstance(rec, dict) and rec.get("mode") in ("reverse", "forward")
            and (rec.get("timings") is None or isinstance(rec.get("timings"), dict))):
        raise broken(f"its gradient-mode record {text[:80]!r} is not a mode, timings and note")
    if settings_mode in ("reverse", "forward") and rec["mode"] != settings_mode:
        raise broken(f"records gradient mode {rec['mode']} for a run whose mode is {settings_mode}")
    return dict(mode=rec["mode"], timings=rec.get("timings"), note=rec.get("note"))


def load_checkpoint(path, template):
    """The state saved by :func:`save_checkpoint`, checked and rebuilt on ``template``'s structure.

    Args:
        path: the checkpoint file.
        template: a fresh state of the run (:meth:`Tuner.init`): its identity, raw parameters and
            optimiser state say what the file must hold.

    Returns:
        The state: ``step``, ``raw``, ``opt_state``, ``history`` (a row's ``params`` where the file
        records them: files written before ``history_params`` do not), ``identity`` and ``mode`` (the
        gradient mode chosen, its timings and note; None where the file does not record one).

    Raises:
        jaxsusp.io.BrokenFileError: the file is empty, truncated, corrupt (fails its checksum) or
            foreign, lacks an array of this run's state, holds one of another shape, or its step
            disagrees with its history or its optimiser's step count; the message names the file
            and says to delete it.
        ValueError: the checkpoint of another tuning run (saying what differs).
    """
    path = os.fspath(path)
    z = io.load_npz(path, fix=_CHECKPOINT_FIX)

    def broken(problem: str) -> io.BrokenFileError:
        return io.BrokenFileError(path, problem, _CHECKPOINT_FIX)

    if "identity" not in z:
        raise broken("has no 'identity' array (not a jaxsusp tuning checkpoint)")
    found = _text_array(z, "identity", broken)
    wanted = template.get("identity", "")
    if found != wanted:
        fresh = f"use a fresh --out directory, or delete {path} to start this run over"
        diffs = identity_differences(found, wanted)
        if diffs is None:
            raise ValueError(f"{path} was written by an earlier jaxsusp, whose checkpoints do not record the start "
                             f"values, warmup, chunking and optimiser settings, so it cannot be checked against "
                             f"this run: {fresh}")
        raise ValueError(f"{path} is the checkpoint of another tuning run ({'; '.join(diffs)}); resuming it "
                         f"would mix the two runs: {fresh}")
    settings = json.loads(wanted) if wanted else {}
    paths_leaves, treedef = jax.tree_util.tree_flatten_with_path(template["opt_state"])
    need = (["step", "history"] + [f"raw/{k}" for k in template["raw"]]
            + [f"opt/{i:04d}" for i in range(len(paths_leaves))])
    missing = [k for k in need if k not in z]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise broken(f"has no {missing[0]!r} array{more} (an incomplete checkpoint, or one of another optimiser)")
    extra = sorted(k for k in z if k.startswith(("opt/", "raw/")) and k not in need)
    if extra:
        raise broken(f"holds {extra[0]!r}, which this run's parameters and optimiser state do not have")
    step_a = z["step"]
    if step_a.shape != () or step_a.dtype.kind not in "iu" or int(step_a) < 0:
        raise broken(f"its step is {step_a.dtype}{list(step_a.shape)} = {step_a!r:.40}, not a count >= 0")
    step = int(step_a)
    expected = [(f"raw/{k}", np.shape(v), "f") for k, v in template["raw"].items()]
    expected += [(f"opt/{i:04d}", np.shape(leaf), np.asarray(leaf).dtype.kind)
                 for i, (_, leaf) in enumerate(paths_leaves)]
    for key, shape, kind in expected:
        a = z[key]
        if a.shape != shape or a.dtype.kind != kind:
            raise broken(f"its {key!r} array is {a.dtype}{list(a.shape)}, where this run's is of shape {list(shape)}")
        if kind == "f" and not np.all(np.isfinite(a)):
            raise broken(f"its {key!r} array holds non-finite values")
    hist_a = z["history"]
    if hist_a.ndim != 2 or hist_a.shape[1] != 3 or hist_a.dtype.kind != "f":
        raise broken(f"its history is {hist_a.dtype}{list(hist_a.shape)}, not rows of (step, train, val)")
    if hist_a.shape[0] != step or not np.array_equal(hist_a[:, 0], np.arange(1, step + 1)):
        raise broken(f"its step ({step}) disagrees with its history ({hist_a.shape[0]} rows, steps "
                     f"{_fmt_steps(hist_a[:, 0])}): it was changed after it was written")
    if not np.all(np.isfinite(hist_a[:, 1])):
        raise broken("its history holds a non-finite training loss")
    columns = parameter_columns(template["raw"])
    params_a = z.get("history_params", np.full((step, len(columns)), np.nan))
    if params_a.shape != (step, len(columns)) or params_a.dtype.kind != "f":
        raise broken(f"its history_params array is {params_a.dtype}{list(params_a.shape)}, where this run's "
                     f"history has {step} rows of {len(columns)} tuned scalars")
    if settings.get("optimizer") == "adam":        # optax's counters count the updates: one per step
        for i, (keypath, _) in enumerate(paths_leaves):
            if getattr(keypath[-1], "name", None) == "count" and int(z[f"opt/{i:04d}"]) != step:
                raise broken(f"its step ({step}) disagrees with its optimiser state, which has taken "
                             f"{int(z[f'opt/{i:04d}'])} steps: it was changed after it was written")
    mode = _check_mode_record(_text_array(z, "mode", broken), settings.get("mode"), broken) if "mode" in z else None
    raw = {k: jnp.asarray(z[f"raw/{k}"]) for k in template["raw"]}
    opt_leaves = [jnp.asarray(z[f"opt/{i:04d}"]) for i in range(len(paths_leaves))]
    hist = [dict(step=int(r[0]), train=float(r[1]), **({"val": float(r[2])} if np.isfinite(r[2]) else {}),
                 **({"params": dict(zip(columns, p.tolist()))} if np.all(np.isfinite(p)) else {}))
            for r, p in zip(hist_a, params_a)]
    return dict(step=step, raw=raw, opt_state=jax.tree_util.tree_unflatten(treedef, opt_leaves),
                history=hist, identity=found, mode=mode)


def _fmt_steps(steps: np.ndarray) -> str:
    """A short text of a history's step column (``1..6``, or the first values)."""
    if steps.size == 0:
        return "none"
    if np.array_equal(steps, np.arange(steps[0], steps[0] + steps.size)):
        return f"{steps[0]:g}..{steps[-1]:g}"
    return ", ".join(f"{v:g}" for v in steps[:4]) + (", ..." if steps.size > 4 else "")
