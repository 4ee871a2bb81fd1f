"""One optimiser step: the compiled loss and gradient programs, the gradient mode, the validation."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import limits
from .._compile import jit
from ..integrate import check_count, real_number
from .checkpoint import run_identity
from .checks import check_problem_memory
from .loss import draw_roads, gradient, loss_and_metrics, loss_from_metrics, training_key, validation_key
from .problem import COMFORT_METRICS, NonFiniteError, TuningProblem, road_cells, variant_cells
from .transforms import initial_raw

__all__ = ["ProgramKey", "forward_mode_can_win", "check_tuner_arguments", "Tuner"]

class ProgramKey:
    """A tuning problem as a static ``jit`` argument. Two keys are equal when their problems build
    the same compiled programs: every field equal (arrays by value) except the values of the loss
    weights, which are arguments of the programs. Tuners, random searches and Pareto points on such
    problems then share one compilation instead of compiling their own."""

    def __init__(self, problem: TuningProblem):
        self.problem = problem
        fields = {f.name: getattr(problem, f.name) for f in dataclasses.fields(problem) if f.name != "weights"}
        fields["weights"] = jax.tree_util.tree_structure(problem.weights)    # the static limits
        leaves, self._treedef = jax.tree_util.tree_flatten(fields)
        self._leaves = tuple(np.asarray(x) if isinstance(x, (jax.Array, np.ndarray)) else x for x in leaves)
        # arrays hash by shape and dtype only (0.0 and -0.0 are equal, their bytes are not); their
        # values are compared in __eq__
        self._hash = hash((self._treedef,) + tuple(
            (x.shape, str(x.dtype)) if isinstance(x, np.ndarray) else x for x in self._leaves))

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        if not isinstance(other, ProgramKey) or other._treedef != self._treedef:
            return False
        for a, b in zip(self._leaves, other._leaves):
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                        and np.array_equal(a, b)):
                    return False
            elif type(a) is not type(b) or a != b:
                return False
        return True


@functools.partial(jit, static_argnames=("key",))
def _loss_program(weights, raw, stream, scale, *, key):
    """``loss_and_metrics`` of ``key``'s problem with ``weights`` (compiled per key)."""
    return loss_and_metrics(dataclasses.replace(key.problem, weights=weights), raw, stream, scale)


@functools.partial(jit, static_argnames=("key", "mode"))
def _gradient_program(weights, raw, stream, scale, *, key, mode):
    """``gradient`` of ``key``'s problem with ``weights`` in ``mode`` (compiled per key and mode)."""
    return gradient(dataclasses.replace(key.problem, weights=weights), raw, stream, scale, mode)


def forward_mode_can_win(n_scalars: int, t_loss: float, t_reverse: float) -> bool:
    """Whether a forward-mode gradient can beat a reverse-mode one.

    Forward mode evaluates the loss and one tangent per scalar, each tangent at least one more pass
    of the rollout.

    Args:
        n_scalars: the tuned scalars.
        t_loss: seconds of the loss alone.
        t_reverse: seconds of a reverse-mode gradient.

    Returns:
        True where ``(1 + n_scalars) * t_loss < t_reverse``.
    """
    return (1 + n_scalars) * t_loss < t_reverse


def check_tuner_arguments(problem, learning_rate, clip, mode, eval_every) -> None:
    """Refuse optimiser settings of :class:`Tuner` and :func:`~jaxsusp.tuning.optimiser.tune` before anything compiles.

    Args:
        problem: must be a :class:`~jaxsusp.tuning.problem.TuningProblem`.
        learning_rate: a finite number > 0, or an optax schedule.
        clip: the global norm the gradient is clipped to, finite > 0.
        mode: ``"auto"``, ``"reverse"`` or ``"forward"``.
        eval_every: steps between validations, >= 1.

    Raises:
        TypeError: ``problem`` is not a tuning problem.
        ValueError: a setting out of range (named).
    """
    if not isinstance(problem, TuningProblem):
        raise TypeError(f"problem = {problem!r:.60} must be a TuningProblem; build one with "
                        f"tune.make_problem(family, names, ...)")
    if not callable(learning_rate):       # an optax schedule is a callable of the step
        lr = real_number(learning_rate)
        if lr is None or not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"learning_rate = {learning_rate!r} must be a finite number > 0 (or an optax schedule)")
    c = real_number(clip)
    if c is None or not (math.isfinite(c) and c > 0):
        raise ValueError(f"clip = {clip!r} must be a finite number > 0 (the global norm the gradient is clipped to)")
    if mode not in ("auto", "reverse", "forward"):
        raise ValueError(f"mode = {mode!r}; allowed: 'auto', 'reverse' or 'forward'")
    check_count("eval_every", eval_every, 1)


class Tuner:
    """An optax optimisation of ``problem``, resumable from its checkpoint file.

    The loss and gradient programs are compiled once per problem (:class:`ProgramKey`) and shared by
    every tuner on an equal problem, whatever its loss weights.

    Args:
        problem: the tuning problem.
        learning_rate: Adam's learning rate, or an optax schedule.
        clip: the global norm the gradient is clipped to.
        optimizer: an optax optimiser in place of Adam with clipping.
        mode: ``"auto"``, ``"reverse"`` or ``"forward"`` (:meth:`choose_mode`).
        eval_every: steps between validations.

    Raises:
        TypeError: ``problem`` is not a tuning problem.
        ValueError: a setting out of range (named).
        jaxsusp.limits.LimitError: forward mode's tangents would not fit in memory.
    """

    def __init__(self, problem: TuningProblem, *, learning_rate: float = 0.05, clip: float = 1.0,
                 optimizer: optax.GradientTransformation | None = None, mode: str = "auto",
                 eval_every: int = 5):
        check_tuner_arguments(problem, learning_rate, clip, mode, eval_every)
        if mode == "forward":
            check_problem_memory(problem, "batch", kind="forward")
        self.problem = problem
        self.opt = optimizer or optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate))
        #: the optimiser's settings in the checkpoint identity (a custom optimiser: only its state's structure)
        lr = float(learning_rate) if isinstance(learning_rate, (int, float, np.number)) else \
            f"schedule {getattr(learning_rate, '__name__', type(learning_rate).__name__)}"
        self.settings = (dict(optimizer="adam", learning_rate=lr, clip=float(clip), mode=mode)
                         if optimizer is None else dict(optimizer="custom", mode=mode))
        self.mode = mode
        self.eval_every = eval_every
        self.val_stream, self.val_scale = draw_roads(problem, validation_key(problem), problem.n_val)
        # compiled once per problem: every step reuses the programs (new roads are new values
        # only), and so do other tuners on an equal problem or one with other loss weights
        key, weights = ProgramKey(problem), problem.weights
        self.value = functools.partial(_loss_program, weights, key=key)
        self.grads = {m: functools.partial(_gradient_program, weights, key=key, mode=m)
                      for m in ("reverse", "forward")}
        self.timings = None      #: seconds per gradient mode, as timed by choose_mode ('auto')
        self.skipped = None      #: why choose_mode did not try forward mode, if it did not
        self.engine = None       #: the engine of the validation rollouts ("native" or "xla"), once run

    def init(self):
        """A fresh state of the run: the start, the optimiser's state and the run's identity.

        Returns:
            ``step`` (0), ``raw``, ``opt_state``, ``history`` (empty), ``identity`` (JSON text) and ``mode`` (None).
        """
        raw = initial_raw(self.problem)
        opt_state = self.opt.init(raw)
        settings = dict(self.settings)
        if settings["optimizer"] == "custom":
            settings["state"] = str(jax.tree_util.tree_structure(opt_state))
        identity = json.dumps(run_identity(self.problem, settings), sort_keys=True, default=str)
        return dict(step=0, raw=raw, opt_state=opt_state, history=[], identity=identity, mode=None)

    def validation(self, raw) -> tuple[float, dict]:
        """The loss and the mean metrics on the held-out roads.

        Args:
            raw: the unconstrained variables.

        Returns:
            ``(loss, {metric: mean over the roads})``.
        """
        loss, m = self.value(raw, self.val_stream, self.val_scale)
        self.engine = m["engine"]          # "native" or "xla": the engine of the rollouts' values
        return float(loss), {k: float(np.nanmean(np.asarray(v))) for k, v in m.items()}

    def validation_by_variant(self, raw) -> list[dict]:
        """The validation report per plant variant, in the order of :func:`~jaxsusp.tuning.problem.variant_cells`.

        Args:
            raw: the unconstrained variables.

        Returns:
            Per variant: its fields, its loss and the means of its metrics on its share of the
            validation roads, and its ISO-weighted comfort as a ratio to its own passive car
            (``heave_ratio``, ``pitch_ratio``, ``roll_ratio``).
        """
        _, m = self.value(raw, self.val_stream, self.val_scale)
        m = {k: np.asarray(v) for k, v in m.items()}
        scale = {a: np.asarray(v) for a, v in self.val_scale.items()}
        _, variant = road_cells(self.problem, self.problem.n_val)
        rows = []
        for j, cell in enumerate(variant_cells(self.problem)):
            sel = variant == j
            mj = {k: v[sel] for k, v in m.items()}
            row = dict(cell, loss=float(loss_from_metrics(self.problem, mj, {a: v[sel] for a, v in scale.items()})))
            for a, k in COMFORT_METRICS:
                row[f"{a}_ratio"] = float(np.mean(mj[k] / scale[a][sel]))
            row.update({k: float(np.nanmean(v)) for k, v in mj.items()})
            rows.append(row)
        return rows

    def choose_mode(self, raw, stream, scale) -> str:
        """'auto': time one reverse-mode gradient (after compiling) and, where it can win, one in
        forward mode; keep the faster.

        Forward mode carries one tangent per tuned scalar, and a tangent costs at least one more
        pass of the rollout: ``(1 + n)`` loss evaluations is its floor. Where that floor is already
        slower than the reverse-mode gradient, forward mode is not compiled or run (``self.skipped``
        says why; docs/tuning.md, "Gradient modes"). Nor is it where its tangents would not fit in
        memory (:func:`~jaxsusp.tuning.checks.check_problem_memory`).

        Args:
            raw: the raw variables to time the gradients at.
            stream: a training batch of roads (:func:`~jaxsusp.tuning.loss.draw_roads`).
            scale: its passive reference per road.

        Returns:
            ``"reverse"`` or ``"forward"`` (``self.mode`` where that is not ``"auto"``).
        """
        if self.mode != "auto":
            return self.mode
        times = {}

        def timed(f, *args):
            jax.block_until_ready(f(*args))      # compile and warm up
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            return time.perf_counter() - t

        times["reverse"] = timed(self.grads["reverse"], raw, stream, scale)
        n = sum(int(np.size(v)) for v in raw.values())
        # the loss on the validation roads (compiled already), scaled down to the batch where that
        # is smaller (never up: a fixed cost per call would be scaled too, and the floor overstated)
        t_val = timed(self.value, raw, self.val_stream, self.val_scale)
        t_loss = t_val * min(1.0, self.problem.batch / self.problem.n_val)
        self.skipped = None
        try:                 # its tangents multiply the memory of a pass: where they cannot fit, it is not tried
            check_problem_memory(self.problem, "batch", kind="forward")
        except limits.LimitError as e:
            self.skipped = f"forward mode not tried: {e}"
        if self.skipped is None and forward_mode_can_win(n, t_loss, times["reverse"]):
            times["forward"] = timed(self.grads["forward"], raw, stream, scale)
        elif self.skipped is None:
            self.skipped = (f"forward mode not tried: {n} tangents cost at least {(1 + n) * t_loss:.3g} s "
                            f"(1 + {n} loss evaluations) against {times['reverse']:.3g} s in reverse mode")
        self.timings = times
        return min(times, key=times.get)

    def step(self, state, mode: str):
        """One optimiser step on the step's fresh training roads.

        Args:
            state: from :meth:`init` or the previous step.
            mode: ``"reverse"`` or ``"forward"``.

        Returns:
            ``(state, loss)``: the next state and the step's training loss.

        Raises:
            NonFiniteError: a non-finite loss or gradient (the step named).
        """
        p = self.problem
        stream, scale = draw_roads(p, training_key(p, state["step"]), p.batch)
        loss, grads = self.grads[mode](state["raw"], stream, scale)
        loss = float(loss)
        bad = [n for n, g in grads.items() if not bool(jnp.all(jnp.isfinite(g)))]
        if not math.isfinite(loss) or bad:
            raise NonFiniteError(
                f"step {state['step'] + 1}: non-finite {'loss ' + repr(loss) if not math.isfinite(loss) else ''}"
                f"{' gradient of ' + ', '.join(bad) if bad else ''}; lower the learning rate, tune fewer "
                f"parameters, or shorten the horizon (truncate = true)")
        updates, opt_state = self.opt.update(grads, state["opt_state"], state["raw"])
        raw = optax.apply_updates(state["raw"], updates)
        raw = {n: raw[n] for n in state["raw"]}     # the problem's order (a tree map sorts a dict's keys)
        return dict(state, step=state["step"] + 1, raw=raw, opt_state=opt_state), loss
