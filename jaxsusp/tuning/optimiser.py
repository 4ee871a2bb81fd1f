"""The tuning loop: steps, validations, checkpoints and a rising validation loss; and the random-search baseline."""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import warnings

import jax
import jax.numpy as jnp

from .. import io
from .._progress import Progress
from ..integrate import check_count
from .checkpoint import history_rows, load_checkpoint, save_checkpoint
from .checks import check_run_length, steps_per_road
from .loss import draw_roads, passive_reference, training_key
from .problem import RisingLossWarning, TuningError, TuningProblem, flat_values
from .transforms import apply, checked_apply, initial_raw
from .tuner import Tuner, check_tuner_arguments

__all__ = ["tune", "tune_locked", "random_search"]

def tune(problem: TuningProblem, steps: int, out_dir: str | None = None, *, learning_rate: float = 0.05,
         mode: str = "auto", eval_every: int = 5, checkpoint_every_steps: int = 5, progress: bool = True,
         optimizer=None, patience: int = 3, on_rising: str = "warn", allow_long: bool = False) -> dict:
    """Run (or resume from ``out_dir/checkpoint.npz``) ``steps`` optimiser steps.

    A checkpoint resumes only into the run that wrote it (:func:`run_identity`: the problem, its
    start values, the learning rate, clipping and mode); another run's, or one already past
    ``steps``, is refused (``ValueError`` saying what differs), and a broken one
    (:class:`jaxsusp.io.BrokenFileError`: corrupt, truncated, or its step not that of its history)
    too. The gradient mode ``auto`` chose is recorded in the checkpoint and reused on resume. The
    tuned parameters are validated at every validation step and at the end (:class:`TuningError`
    naming the step). ``out_dir`` is locked for the run (:func:`jaxsusp.io.output_lock`).

    With ``out_dir``, ``out_dir/history.csv`` is rewritten from the history at every checkpoint and
    at the end (:func:`~jaxsusp.tuning.checkpoint.history_rows`: the step, the training and
    validation losses, every tuned scalar after the step), so a resumed run's file is the
    uninterrupted run's. The progress output starts before anything compiles: a status line names
    each stage before the first step (the passive reference, the loss, the gradient).

    Args:
        problem: the tuning problem (:func:`make_problem`; one without its passive ``reference``,
            as :func:`~jaxsusp.tuning.recipe.checked_recipe_problem` gives, has it computed first).
        steps: optimiser steps in all (a resumed run continues to it).
        out_dir: where the checkpoint is kept (None: no checkpoint).
        learning_rate: Adam's learning rate (or an optax schedule).
        mode: ``"auto"``, ``"reverse"`` or ``"forward"``.
        eval_every: steps between validations (the last step is always validated).
        checkpoint_every_steps: steps between checkpoints (the last, and a stop, always write one).
        progress: show a progress bar (and warnings as lines of it) on stderr.
        optimizer: an optax optimiser in place of Adam with clipping.
        patience: validations in a row (counting the start) whose loss rises before a
            :class:`RisingLossWarning`.
        on_rising: ``"warn"``, or ``"stop"``: end the run at that validation (``stopped`` says so).
        allow_long: accept a run beyond :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps (:func:`work_estimate`).

    Returns:
        A dict with the tuned raw parameters, the tuned (vehicle, controller), the loss history
        (train every step, validation every ``eval_every``, ``params``: the tuned scalars after the
        step by :func:`~jaxsusp.tuning.problem.flat_names` name), the validation metrics before and after,
        the gradient ``mode`` with its ``timings`` and ``mode_note``, ``stopped`` (None, or
        ``{"step", "reason"}`` where ``on_rising = "stop"`` ended the run) and ``warnings`` (the
        messages of the run's :class:`RisingLossWarning`), ``engine`` (``"native"`` or ``"xla"``, the
        engine that ran the rollouts' values); with plant variants also ``before_by_variant``
        and ``after_by_variant`` (:meth:`Tuner.validation_by_variant`).

    Raises:
        jaxsusp.limits.LimitError: the run is longer than the limit (without ``allow_long``).
        jaxsusp.io.OutputLocked: another process is writing into ``out_dir``.
    """
    check_count("steps", steps, 0)
    check_tuner_arguments(problem, learning_rate, 1.0, mode, eval_every)
    check_run_length(steps, problem.batch, problem.n_val, steps_per_road(problem), eval_every, allow_long=allow_long)
    kw = dict(learning_rate=learning_rate, mode=mode, eval_every=eval_every,
              checkpoint_every_steps=checkpoint_every_steps, progress=progress, optimizer=optimizer,
              patience=patience, on_rising=on_rising)
    if not out_dir:
        return tune_locked(problem, steps, None, **kw)
    with io.output_lock(out_dir, "jaxsusp tune"):
        return tune_locked(problem, steps, out_dir, **kw)


def tune_locked(problem: TuningProblem, steps: int, out_dir, *, learning_rate, mode, eval_every, checkpoint_every_steps,
          progress, optimizer, patience, on_rising, stacklevel: int = 3) -> dict:
    """:func:`tune` once its size is checked and ``out_dir`` locked by the caller.

    Args:
        problem: the tuning problem.
        steps: optimiser steps in all.
        out_dir: where the checkpoint is kept (None: no checkpoint).
        learning_rate: as :func:`tune`'s.
        mode: as :func:`tune`'s.
        eval_every: as :func:`tune`'s.
        checkpoint_every_steps: as :func:`tune`'s.
        progress: as :func:`tune`'s.
        optimizer: as :func:`tune`'s.
        patience: as :func:`tune`'s.
        on_rising: as :func:`tune`'s.
        stacklevel: the warnings' frame: the caller of the public function.

    Returns:
        As :func:`tune`.
    """
    check_count("checkpoint_every_steps", checkpoint_every_steps, 1)
    check_count("patience", patience, 1)
    if on_rising not in ("warn", "stop"):
        raise ValueError(f"on_rising = {on_rising!r}; allowed: 'warn' or 'stop'")
    ckpt = os.path.join(out_dir, "checkpoint.npz") if out_dir else None
    with Progress(steps, f"tune {problem.family}", unit="step", disable=not progress) as bar:
        if not problem.reference:
            bar.status("the passive car's reference on the validation roads: compiling its rollouts ...")
            problem = dataclasses.replace(problem, reference=passive_reference(problem))
        tuner = Tuner(problem, learning_rate=learning_rate, mode=mode, eval_every=eval_every, optimizer=optimizer)
        state = tuner.init()
        if out_dir:
            os.makedirs(out_dir, exist_ok=True)
        if ckpt and os.path.exists(ckpt):
            state = load_checkpoint(ckpt, state)
            if state["step"] > steps:
                raise TuningError(f"{ckpt} is at step {state['step']}, past the {steps} steps asked for: a run cannot "
                                  f"be shortened (the parameters of step {steps} are not kept); ask for at least "
                                  f"{state['step']} steps to take its result, or use a fresh --out directory (or "
                                  f"delete {ckpt}) for a {steps}-step run")
            bar.skip(state["step"])
        bar.status("the loss: compiling it, validating the start ...")
        before_loss, before = tuner.validation(initial_raw(problem))
        compiled = False         # the gradient program: compiled by choose_mode where it times the modes
        if state["mode"]:        # chosen when the run started: a resume keeps it without timing again
            chosen, tuner.timings, tuner.skipped = state["mode"]["mode"], state["mode"]["timings"], state["mode"]["note"]
        else:
            if mode == "auto":
                bar.status("the gradient mode: compiling and timing each ...")
            stream, scale = draw_roads(problem, training_key(problem, state["step"]), problem.batch)
            chosen = tuner.choose_mode(state["raw"], stream, scale)
            compiled = mode == "auto"
            state["mode"] = dict(mode=chosen, timings=tuner.timings, note=tuner.skipped)
        points = [(0, before_loss)] + [(h["step"], h["val"]) for h in state["history"] if "val" in h]

        def stop_reason():
            return (f"the validation loss rose {_streak(points)} evaluations in a row by step {points[-1][0]} "
                    f"(on_rising = 'stop', patience = {patience})")

        stopped = None
        if on_rising == "stop" and _streak(points) >= patience and state["step"] < steps:
            stopped = dict(step=state["step"], reason=stop_reason())
        if not compiled and state["step"] < steps and stopped is None:
            bar.status(f"the {chosen}-mode gradient: compiling it (the first step) ...")
        while state["step"] < steps and stopped is None:
            state, loss = tuner.step(state, chosen)
            entry = dict(step=state["step"], train=loss, params=flat_values(apply(problem, state["raw"]), problem.names))
            if state["step"] % eval_every == 0 or state["step"] == steps:
                checked_apply(problem, state["raw"], state["step"])
                entry["val"], _ = tuner.validation(state["raw"])
                points.append((state["step"], entry["val"]))
                if _streak(points) == patience:
                    text = _rising_warnings(points, patience)[-1]
                    warnings.warn(text, RisingLossWarning, stacklevel=stacklevel)
                    _say(bar, text)
                if on_rising == "stop" and _streak(points) >= patience and state["step"] < steps:
                    stopped = dict(step=state["step"], reason=stop_reason())
            state["history"].append(entry)
            bar.update(1, train=loss, **({"val": entry["val"]} if "val" in entry else {}))
            if ckpt and (state["step"] % checkpoint_every_steps == 0 or state["step"] == steps or stopped):
                save_checkpoint(ckpt, state)
                io.write_csv_atomic(os.path.join(out_dir, "history.csv"), history_rows(state))
        if stopped:
            _say(bar, f"stopped at step {stopped['step']}: {stopped['reason']}")
    if out_dir:                  # also where no step ran now: the file of a finished or stopped run
        io.write_csv_atomic(os.path.join(out_dir, "history.csv"), history_rows(state))
    vehicle, ctrl = checked_apply(problem, state["raw"], state["step"])
    after_loss, after = tuner.validation(state["raw"])
    notes = _rising_warnings(points, patience)     # from the history: the same for a resumed run
    if after_loss > before_loss:
        text = (f"the validation loss after tuning ({after_loss:.4g}) is above the start's ({before_loss:.4g}): the "
                f"tuned parameters are worse than the start; lower the learning rate")
        warnings.warn(text, RisingLossWarning, stacklevel=stacklevel)
        if progress:
            print(f"warning: {text}", file=sys.stderr, flush=True)
        notes.append(text)
    by_variant = {}
    if problem.variants:
        by_variant = dict(before_by_variant=tuner.validation_by_variant(initial_raw(problem)),
                          after_by_variant=tuner.validation_by_variant(state["raw"]))
    return dict(raw=state["raw"], vehicle=vehicle, controller=ctrl, history=state["history"], mode=chosen,
                before=dict(loss=before_loss, **before), after=dict(loss=after_loss, **after),
                timings=tuner.timings, mode_note=tuner.skipped, stopped=stopped, warnings=notes, engine=tuner.engine,
                **by_variant)


def _streak(points: list) -> int:
    """How many evaluations in a row the validation loss has risen at the end of ``points``
    (``(step, loss)`` pairs, the start first)."""
    n = 0
    while n + 1 < len(points) and points[-1 - n][1] > points[-2 - n][1]:
        n += 1
    return n


def _rising_warnings(points: list, patience: int) -> list[str]:
    """One message per evaluation of ``points`` (``(step, loss)``, the start first) where the
    validation loss has just risen ``patience`` times in a row."""
    out, run = [], 0
    for i in range(1, len(points)):
        run = run + 1 if points[i][1] > points[i - 1][1] else 0
        if run == patience:
            seq = " -> ".join(f"{v:.4g}" for _, v in points[i - patience:i + 1])
            out.append(f"step {points[i][0]}: the validation loss rose {patience} evaluations in a row ({seq}); "
                       f"the learning rate may be too high")
    return out


def _say(bar: Progress, text: str) -> None:
    """A warning as a line of the progress output (below the bar on a terminal)."""
    if not bar.disable:
        bar.stream.write(("\n" if bar.tty else "") + f"warning: {text}\n")
        bar.stream.flush()


def random_search(problem: TuningProblem, n_candidates: int, *, spread: float = 1.0, seed: int = 1) -> dict:
    """Gradient-free baseline: random candidates around the start, the best kept by its training loss.

    ``n_candidates`` points with raw ~ N(0, spread^2) (the first is the start), each evaluated on a
    fresh training batch like one gradient step (same number of rollouts): each candidate meets a
    different batch, as each gradient step does.

    Args:
        problem: the tuning problem.
        n_candidates: the candidates.
        spread: the standard deviation of the raw variables.
        seed: the candidates' PRNG seed.

    Returns:
        ``raw`` (the best candidate), ``val`` (its validation loss) and ``history`` (the running best
        *training* loss per candidate).
    """
    tuner = Tuner(problem)
    key = jax.random.PRNGKey(seed)
    best, best_loss, curve = initial_raw(problem), math.inf, []
    for i in range(n_candidates):
        cand = {n: spread * jax.random.normal(jax.random.fold_in(jax.random.fold_in(key, i), j), jnp.shape(v))
                for j, (n, v) in enumerate(initial_raw(problem).items())} if i else initial_raw(problem)
        stream, scale = draw_roads(problem, training_key(problem, i), problem.batch)
        loss = float(tuner.value(cand, stream, scale)[0])
        if loss < best_loss:
            best, best_loss = cand, loss
        curve.append(dict(step=i + 1, train=best_loss))
    val, _ = tuner.validation(best)
    return dict(raw=best, val=val, history=curve)
