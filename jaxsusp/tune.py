"""Gradient-based tuning of controllers (and passive parameters) through whole rollouts.

A tuning problem is a controller family, a set of parameters to tune (selected by name), a loss
built from the metrics, and roads: every optimiser step draws fresh ISO 8608 realisations (generated
inside the rollout, at several speeds), and a fixed held-out set is evaluated every few steps.

The loss (dimensionless, 1 for the passive car with unit weights)::

    L = sum_a w_a * a_w,rms / a_w,rms(passive)          a = heave (Wk), pitch, roll (We)
        + w_travel * (travel_excess_rms / limit)^2 * 1e2
        + w_tyre   * (0.002 softplus((tyre_load_ratio - bound) / 0.002) / bound)^2 * 1e2
        + w_force  * (force_excess_rms / force_limit)^2 * 1e2

with the smooth excess measures of :func:`jaxsusp.streaming.streaming_summary`. Parameters are
optimised in an unconstrained space: a positive parameter ``p = p0 softplus(r + c)`` (``r = 0``
at the start, ``softplus(c) = 1``), so every parameter moves on a relative scale and stays
positive; unconstrained ones (fuzzy centres) as ``p = p0 + s r``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from typing import Any, Callable

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from . import config, controllers, io, road
from ._compile import jit
from ._progress import Progress
from ._tree import param, pytree_dataclass, static
from .config import Field, Spec
from .params import VehicleParams
from .simulate import simulate_metrics

__all__ = ["TuningProblem", "make_problem", "loss_and_metrics", "Tuner", "tune", "load_recipe", "gradient",
           "random_search", "forward_mode_can_win", "FAMILIES"]

_C0 = math.log(math.e - 1.0)          # softplus(_C0) = 1
FAMILIES = ("passive", "skyhook", "lqr", "psmc")
#: parameters that may take any sign (tuned additively, on the scale of their span)
_UNCONSTRAINED = {"centres"}
#: tunable names per family (``vehicle.<field>`` tunes the passive car itself)
TUNABLE = {
    "passive": ("vehicle.c1", "vehicle.c2", "vehicle.c3", "vehicle.ks"),
    "skyhook": ("c_sky", "vehicle.c1"),
    "lqr": ("w_acc", "w_defl", "w_tyre", "w_force"),
    "psmc": ("k1", "k0", "T", "Q", "R", "eta", "eps", "rate", "centres", "widths", "ref_hz", "groundhook"),
}


@pytree_dataclass
class LossWeights:
    """Weights of the loss terms and the limits they protect (see the module docstring).

    A pytree: the weights and the tyre-load bound are arguments of the compiled loss (problems that
    differ only in them share one compilation, as the points of a Pareto front do); the travel and
    force limits shape the streaming metrics and are static."""

    heave: float = param(1.0)
    pitch: float = param(1.0)
    roll: float = param(1.0)
    travel: float = param(1.0)
    tyre: float = param(1.0)
    force: float = param(1.0)
    # the order of the fields is that of the checkpoints' identity strings (dataclasses.astuple):
    # keep it, or the checkpoints and Pareto points written before no longer resume
    travel_limit: float = static(0.08, doc="suspension travel limit [m]")
    tyre_bound: float = param(1.0 / 3.0, doc="RMS dynamic tyre load / static load bound")
    force_limit: float = static(3000.0, doc="actuator force limit [N]")


@dataclasses.dataclass(frozen=True)
class TuningProblem:
    """Everything that defines a tuning run (static: part of the compiled programs)."""

    family: str
    names: tuple                      #: tuned parameter names
    base_vehicle: Any                 #: VehicleParams of the plant
    base_controller: Any              #: the starting controller
    weights: LossWeights
    road_class: Any = "C"
    speeds: tuple = (20.0,)
    duration: float = 10.0
    dt: float = 1e-3
    warmup: float = 2.0
    batch: int = 256                  #: roads per step (split across the speeds)
    n_val: int = 256                  #: held-out roads
    #: steps per checkpointed chunk of the scan. 200 measured best at 1024 roads x 10 s, dt = 1 ms
    #: (benchmarks/RESULTS.md): 0.27 GB more than the forward pass, where 100, 125, 250, 400 and 500
    #: all took 1.1 GB (XLA allocated ~0.8 GB beyond its own temp estimate); same time within noise
    checkpoint_every: int = 200
    truncate: bool = False
    fixed_roads: bool = False         #: every step on the same training roads (deterministic descent)
    seed: int = 0
    reference: dict = dataclasses.field(default_factory=dict)   #: passive weighted RMS per speed

    def __hash__(self):
        return hash((self.family, self.names, self.speeds, self.duration, self.dt, self.batch, self.seed))


def _get(problem_or_pair, name):
    vehicle, ctrl = problem_or_pair
    if name.startswith("vehicle."):
        return getattr(vehicle, name.split(".", 1)[1])
    return getattr(ctrl, name)


def initial_raw(problem: TuningProblem) -> dict:
    """The unconstrained starting point: zeros of each parameter's shape."""
    pair = (problem.base_vehicle, problem.base_controller)
    return {n: jnp.zeros(jnp.shape(_get(pair, n)), jnp.result_type(float)) for n in problem.names}


def _span(p0):
    return jnp.maximum(jnp.max(jnp.abs(p0)), 1e-12)


def apply(problem: TuningProblem, raw: dict):
    """``(vehicle, controller)`` with the tuned parameters set from the unconstrained ``raw``."""
    vehicle, ctrl = problem.base_vehicle, problem.base_controller
    v_changes, c_changes = {}, {}
    for name, r in raw.items():
        p0 = jnp.asarray(_get((vehicle, ctrl), name))
        base = name.split(".", 1)[-1]
        if base in _UNCONSTRAINED:
            value = p0 + _span(p0) * r
        else:
            value = p0 * jax.nn.softplus(r + _C0)
        (v_changes if name.startswith("vehicle.") else c_changes)[base] = value
    if v_changes:
        vehicle = vehicle.replace(**v_changes)
        if problem.family == "skyhook":          # the controller's model follows the plant's damper
            ctrl = ctrl.replace(model=ctrl.model.replace(**{k: v for k, v in v_changes.items()}))
    if c_changes:
        ctrl = ctrl.replace(**c_changes)
    return vehicle, ctrl


def _roads(problem: TuningProblem, key, n: int, with_scale: bool = True):
    """``n`` fresh roads split evenly over the problem's speeds, generated in the rollout, and the
    passive reference of each road's speed (the loss's normalisation)."""
    keys = jax.random.split(key, n)
    speeds = np.repeat(np.asarray(problem.speeds, float), -(-n // len(problem.speeds)))[:n]
    wheelbase = float(problem.base_vehicle.a + problem.base_vehicle.b)
    stream = road.iso8608_stream(keys, problem.road_class, speeds, problem.duration, problem.dt,
                                 wheelbase=wheelbase)
    if not with_scale:
        return stream, speeds
    ref = problem.reference
    scale = {a: jnp.asarray([ref[a][float(s)] for s in speeds]) for a in ("heave", "pitch", "roll")}
    return stream, scale


def evaluate(problem: TuningProblem, vehicle, ctrl, stream):
    """Streaming metrics of (vehicle, controller) on ``stream``'s roads (batch of cars)."""
    return simulate_metrics(vehicle, ctrl, stream, problem.dt, warmup=problem.warmup, bands=(),
                            checkpoint_every=problem.checkpoint_every, truncate=problem.truncate,
                            travel_limit=problem.weights.travel_limit,
                            force_limit=problem.weights.force_limit)


def loss_from_metrics(problem: TuningProblem, m: dict, scale: dict) -> jax.Array:
    """The loss of the module docstring, averaged over the roads (``scale``: the passive
    reference per road, from :func:`_roads`)."""
    w = problem.weights
    comfort = (w.heave * m["heave_acc_wk_rms"] / scale["heave"] + w.pitch * m["pitch_acc_we_rms"] / scale["pitch"]
               + w.roll * m["roll_acc_we_rms"] / scale["roll"])
    travel = w.travel * 1e2 * (m["travel_excess_rms"] / w.travel_limit) ** 2
    # softplus with a 0.002 corner: the excess over the bound, smooth where it starts
    tyre_excess = 0.002 * jax.nn.softplus((m["tyre_load_ratio"] - w.tyre_bound) / 0.002)
    tyre = w.tyre * 1e2 * (tyre_excess / w.tyre_bound) ** 2
    force = w.force * 1e2 * (m["force_excess_rms"] / w.force_limit) ** 2
    return jnp.mean(comfort + travel + tyre + force)


def loss_and_metrics(problem: TuningProblem, raw: dict, stream, scale):
    vehicle, ctrl = apply(problem, raw)
    m = evaluate(problem, vehicle, ctrl, stream)
    return loss_from_metrics(problem, m, scale), m


def gradient(problem: TuningProblem, raw: dict, stream, scale, mode: str = "reverse"):
    """``(loss, grad)`` by reverse mode (checkpointed scan) or forward mode (``jacfwd``: no stored
    trajectory, cost ~ one forward pass per parameter)."""
    f = lambda r: loss_and_metrics(problem, r, stream, scale)[0]  # noqa: E731
    if mode == "reverse":
        return jax.value_and_grad(f)(raw)
    if mode == "forward":
        flat, unravel = jax.flatten_util.ravel_pytree(raw)
        g = lambda v: f(unravel(v))  # noqa: E731
        value = g(flat)
        jac = jax.jacfwd(g)(flat)
        return value, unravel(jac)
    raise ValueError(f"mode = {mode!r}; allowed: 'reverse', 'forward' or 'auto'")


def make_problem(family: str, names=None, *, vehicle: VehicleParams | None = None, controller=None,
                 weights: LossWeights | None = None, **kw) -> TuningProblem:
    """A :class:`TuningProblem`; the passive car's weighted RMS at each speed (on the held-out
    roads) normalises the comfort terms."""
    if family not in FAMILIES:
        raise ValueError(f"family = {family!r}; allowed: {', '.join(FAMILIES)}")
    vehicle = VehicleParams.paper() if vehicle is None else vehicle
    if controller is None:
        controller = {"passive": lambda: controllers.passive(),
                      "skyhook": lambda: controllers.skyhook(3000.0, ideal=True, u_max=3000.0, model=vehicle),
                      "lqr": lambda: controllers.lqr(vehicle),
                      "psmc": lambda: controllers.psmc(vehicle)}[family]()
    names = tuple(names or TUNABLE[family][:1])
    n_speeds = len(kw.get("speeds", (20.0,)))
    for what in ("batch", "n_val"):
        n = kw.get(what, 256)
        if n % n_speeds:
            raise ValueError(f"{what} = {n} must be a multiple of the {n_speeds} speeds (every speed needs roads)")
    for n in names:
        if n not in TUNABLE[family]:
            raise ValueError(f"cannot tune {n!r} for {family}; allowed: {', '.join(TUNABLE[family])}")
    problem = TuningProblem(family=family, names=names, base_vehicle=vehicle, base_controller=controller,
                            weights=weights or LossWeights(), **kw)
    for n in names:
        base = n.split(".", 1)[-1]
        if base not in _UNCONSTRAINED and np.any(np.asarray(_get((vehicle, controller), n)) == 0):
            raise ValueError(f"{n} starts at 0: tuned on a relative scale (p0 softplus(r)), it could never "
                             f"move; start it at a small positive value")
    return dataclasses.replace(problem, reference=_passive_reference(problem))


def _passive_reference(problem: TuningProblem) -> dict:
    stream, speeds = _roads(problem, _val_key(problem), problem.n_val, with_scale=False)
    m = evaluate(problem, problem.base_vehicle, controllers.passive(), stream)
    out = {}
    for a, k in (("heave", "heave_acc_wk_rms"), ("pitch", "pitch_acc_we_rms"), ("roll", "roll_acc_we_rms")):
        v = np.asarray(m[k])
        out[a] = {float(s): float(np.mean(v[speeds == s])) for s in problem.speeds}
    return out


def _val_key(problem):
    return jax.random.fold_in(jax.random.PRNGKey(problem.seed), 2 ** 31 - 1)


def _train_key(problem, step):
    step = 0 if problem.fixed_roads else step
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(problem.seed), 1), step)


class _ProgramKey:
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
        if not isinstance(other, _ProgramKey) or other._treedef != self._treedef:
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
    """Whether a forward-mode gradient of ``n_scalars`` tuned scalars can beat a reverse-mode one
    that took ``t_reverse`` s, where the loss alone takes ``t_loss`` s: forward mode evaluates the
    loss and one tangent per scalar, each tangent at least one more pass of the rollout."""
    return (1 + n_scalars) * t_loss < t_reverse


class Tuner:
    """An optax optimisation of ``problem``, resumable from its checkpoint file."""

    def __init__(self, problem: TuningProblem, *, learning_rate: float = 0.05, clip: float = 1.0,
                 optimizer: optax.GradientTransformation | None = None, mode: str = "auto",
                 eval_every: int = 5):
        self.problem = problem
        self.opt = optimizer or optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate))
        self.mode = mode
        self.eval_every = eval_every
        self.val_stream, self.val_scale = _roads(problem, _val_key(problem), problem.n_val)
        # compiled once per problem: every step reuses the programs (new roads are new values
        # only), and so do other tuners on an equal problem or one with other loss weights
        key, weights = _ProgramKey(problem), problem.weights
        self.value = functools.partial(_loss_program, weights, key=key)
        self.grads = {m: functools.partial(_gradient_program, weights, key=key, mode=m)
                      for m in ("reverse", "forward")}
        self.timings = None      #: seconds per gradient mode, as timed by choose_mode ('auto')
        self.skipped = None      #: why choose_mode did not try forward mode, if it did not

    def init(self):
        raw = initial_raw(self.problem)
        p = self.problem
        identity = (f"{p.family}:{','.join(p.names)}:{p.road_class}:{p.speeds}:{p.duration}:{p.dt}:{p.batch}:"
                    f"{p.n_val}:{p.seed}:{dataclasses.astuple(p.weights)}")
        return dict(step=0, raw=raw, opt_state=self.opt.init(raw), history=[], identity=identity)

    def validation(self, raw) -> tuple[float, dict]:
        loss, m = self.value(raw, self.val_stream, self.val_scale)
        return float(loss), {k: float(np.nanmean(np.asarray(v))) for k, v in m.items()}

    def choose_mode(self, raw, stream, scale) -> str:
        """'auto': time one reverse-mode gradient (after compiling) and, where it can win, one in
        forward mode; keep the faster.

        Forward mode carries one tangent per tuned scalar, and a tangent costs at least one more
        pass of the rollout (measured 1.2-3.5 passes each, ``benchmarks/RESULTS.md``): ``(1 + n)``
        loss evaluations is its floor. Where that floor is already slower than the reverse-mode
        gradient (PSMC with a dozen scalars: ~12 passes against ~5), forward mode is not compiled
        or run (``self.skipped`` says why); its gradient would cost 15-30 s per call at 256 roads."""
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
        if forward_mode_can_win(n, t_loss, times["reverse"]):
            times["forward"] = timed(self.grads["forward"], raw, stream, scale)
        else:
            self.skipped = (f"forward mode not tried: {n} tangents cost at least {(1 + n) * t_loss:.3g} s "
                            f"(1 + {n} loss evaluations) against {times['reverse']:.3g} s in reverse mode")
        self.timings = times
        return min(times, key=times.get)

    def step(self, state, mode: str):
        p = self.problem
        stream, scale = _roads(p, _train_key(p, state["step"]), p.batch)
        loss, grads = self.grads[mode](state["raw"], stream, scale)
        loss = float(loss)
        bad = [n for n, g in grads.items() if not bool(jnp.all(jnp.isfinite(g)))]
        if not math.isfinite(loss) or bad:
            raise FloatingPointError(
                f"step {state['step']}: non-finite {'loss ' + repr(loss) if not math.isfinite(loss) else ''}"
                f"{' gradient of ' + ', '.join(bad) if bad else ''}; lower the learning rate, tune fewer "
                f"parameters, or shorten the horizon (truncate = true)")
        updates, opt_state = self.opt.update(grads, state["opt_state"], state["raw"])
        raw = optax.apply_updates(state["raw"], updates)
        return dict(state, step=state["step"] + 1, raw=raw, opt_state=opt_state), loss


def save_checkpoint(path, state):
    """Raw parameters, optimiser state, step and history as a plain .npz (no pickle), atomically."""
    leaves = jax.tree_util.tree_leaves(state["opt_state"])
    arrays = {f"raw/{k}": np.asarray(v) for k, v in state["raw"].items()}
    arrays.update({f"opt/{i:04d}": np.asarray(v) for i, v in enumerate(leaves)})
    hist = state["history"]
    arrays["step"] = np.asarray(state["step"])
    arrays["identity"] = np.frombuffer(state.get("identity", "").encode(), dtype=np.uint8)
    arrays["history"] = np.asarray([[h["step"], h["train"], h.get("val", np.nan)] for h in hist], float).reshape(-1, 3)
    io.save_npz_atomic(path, arrays)


def load_checkpoint(path, template):
    """The state saved by :func:`save_checkpoint`, rebuilt on ``template``'s optimiser structure."""
    z = io.load_npz(path)
    found = bytes(z["identity"]).decode() if "identity" in z else ""
    if found != template.get("identity", ""):
        raise ValueError(f"{path} is the checkpoint of another tuning problem ({found or 'unknown'}); "
                         f"this one is {template.get('identity')}: use another --out directory")
    raw = {k: jnp.asarray(z[f"raw/{k}"]) for k in template["raw"]}
    leaves, treedef = jax.tree_util.tree_flatten(template["opt_state"])
    opt_leaves = [jnp.asarray(z[f"opt/{i:04d}"]) for i in range(len(leaves))]
    hist = [dict(step=int(r[0]), train=float(r[1]), **({"val": float(r[2])} if np.isfinite(r[2]) else {}))
            for r in z["history"]]
    return dict(step=int(z["step"]), raw=raw, opt_state=jax.tree_util.tree_unflatten(treedef, opt_leaves),
                history=hist, identity=found)


def tune(problem: TuningProblem, steps: int, out_dir: str | None = None, *, learning_rate: float = 0.05,
         mode: str = "auto", eval_every: int = 5, checkpoint_every_steps: int = 5, progress: bool = True,
         optimizer=None) -> dict:
    """Run (or resume from ``out_dir/checkpoint.npz``) ``steps`` optimiser steps.

    Returns a dict with the tuned raw parameters, the tuned (vehicle, controller), the loss history
    (train every step, validation every ``eval_every``) and the validation metrics before and after.
    """
    tuner = Tuner(problem, learning_rate=learning_rate, mode=mode, eval_every=eval_every, optimizer=optimizer)
    state = tuner.init()
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
    ckpt = os.path.join(out_dir, "checkpoint.npz") if out_dir else None
    if ckpt and os.path.exists(ckpt):
        state = load_checkpoint(ckpt, state)
    before_loss, before = tuner.validation(initial_raw(problem))
    stream, scale = _roads(problem, _train_key(problem, state["step"]), problem.batch)
    chosen = tuner.choose_mode(state["raw"], stream, scale)
    with Progress(steps, f"tune {problem.family}", unit="step", disable=not progress) as bar:
        bar.update(min(state["step"], steps))
        while state["step"] < steps:
            state, loss = tuner.step(state, chosen)
            entry = dict(step=state["step"], train=loss)
            if state["step"] % eval_every == 0 or state["step"] == steps:
                entry["val"], _ = tuner.validation(state["raw"])
            state["history"].append(entry)
            bar.update(1, train=loss, **({"val": entry["val"]} if "val" in entry else {}))
            if ckpt and (state["step"] % checkpoint_every_steps == 0 or state["step"] == steps):
                save_checkpoint(ckpt, state)
    after_loss, after = tuner.validation(state["raw"])
    vehicle, ctrl = apply(problem, state["raw"])
    return dict(raw=state["raw"], vehicle=vehicle, controller=ctrl, history=state["history"], mode=chosen,
                before=dict(loss=before_loss, **before), after=dict(loss=after_loss, **after),
                timings=tuner.timings, mode_note=tuner.skipped)


def random_search(problem: TuningProblem, n_candidates: int, *, spread: float = 1.0, seed: int = 1) -> dict:
    """Gradient-free baseline: ``n_candidates`` points around the start (raw ~ N(0, spread^2)), each
    evaluated on a fresh training batch like one gradient step (same number of rollouts), the best
    kept by its training loss; returns its raw parameters, its validation loss and the running best
    *training* loss per candidate (``history``). Each candidate meets a different batch, as each
    gradient step does."""
    tuner = Tuner(problem)
    key = jax.random.PRNGKey(seed)
    best, best_loss, curve = initial_raw(problem), math.inf, []
    for i in range(n_candidates):
        cand = {n: spread * jax.random.normal(jax.random.fold_in(jax.random.fold_in(key, i), j), jnp.shape(v))
                for j, (n, v) in enumerate(initial_raw(problem).items())} if i else initial_raw(problem)
        stream, scale = _roads(problem, _train_key(problem, i), problem.batch)
        loss = float(tuner.value(cand, stream, scale)[0])
        if loss < best_loss:
            best, best_loss = cand, loss
        curve.append(dict(step=i + 1, train=best_loss))
    val, _ = tuner.validation(best)
    return dict(raw=best, val=val, history=curve)


# ------------------------------------------------------------------------------- recipes (TOML)

_RECIPE = Spec({
    "name": Field((str,), "recipe name", default="tune"),
    "family": Field((str,), "controller family", required=True, check=config.one_of(*FAMILIES)),
    "parameters": Field((list,), "names of the tuned parameters", required=True),
    "steps": Field((int,), "optimiser steps", default=50, check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "learning_rate": Field((float,), "Adam learning rate", default=0.05, check=config.positive),
    "mode": Field((str,), "gradient mode", default="auto", check=config.one_of("auto", "reverse", "forward")),
    "eval_every": Field((int,), "steps between validations", default=5,
                        check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "seed": Field((int,), "PRNG seed", default=0, check=lambda v: None if v >= 0 else f"{v} must be >= 0"),
})
_ROADS = Spec({
    "road_class": Field((str, float), "ISO 8608 class or Gd(n0)", default="C"),
    "speeds": Field((list,), "speeds [m/s]", default=[20.0]),
    "duration": Field((float,), "seconds per road", default=10.0, check=config.positive),
    "dt": Field((float,), "step [s]", default=1e-3, check=config.positive),
    "warmup": Field((float,), "dropped from the metrics [s]", default=2.0, check=config.nonnegative),
    "batch": Field((int,), "roads per step", default=256, check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "validation": Field((int,), "held-out roads", default=256, check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "checkpoint_every": Field((int,), "steps per checkpointed scan chunk", default=200,
                              check=lambda v: None if v >= 1 else f"{v} must be >= 1"),
    "truncate": Field((bool,), "truncated backpropagation at chunk boundaries", default=False),
})
_LOSS = Spec({k: Field((float,), f"loss weight/limit {k}", default=getattr(LossWeights(), k),
                       check=config.nonnegative if k in ("heave", "pitch", "roll", "travel", "tyre", "force")
                       else config.positive)
              for k in (f.name for f in dataclasses.fields(LossWeights))})


def load_recipe(path) -> dict:
    """Parse and validate a tuning recipe; errors name the key and the line."""
    doc = config.load(path)
    for key in doc.data:
        if key not in ("tune", "roads", "loss", "controller"):
            raise doc.error((key,), "unknown table; allowed: tune, roads, loss, controller")
    if "tune" not in doc.data:
        raise doc.error((), "missing table [tune]")
    t = _RECIPE.check(doc, doc.data["tune"], ("tune",))
    r = _ROADS.check(doc, doc.data.get("roads", {}), ("roads",))
    w = _LOSS.check(doc, doc.data.get("loss", {}), ("loss",))
    for n in t["parameters"]:
        if n not in TUNABLE[t["family"]]:
            raise doc.error(("tune", "parameters"), f"cannot tune {n!r} for {t['family']}; allowed: "
                                                    f"{', '.join(TUNABLE[t['family']])}")
    for s in r["speeds"]:
        if not (isinstance(s, (int, float)) and s > 0):
            raise doc.error(("roads", "speeds"), f"{s!r} must be > 0")
    try:
        road.gd_n0(r["road_class"])
        VehicleParams.paper().validate(r["dt"])
    except ValueError as e:
        raise doc.error(("roads",), str(e)) from None
    if r["warmup"] >= r["duration"]:
        raise doc.error(("roads", "warmup"), f"{r['warmup']} s must be shorter than duration = {r['duration']} s")
    ctrl = doc.data.get("controller", {})
    return dict(tune=t, roads=r, loss=LossWeights(**w), controller=ctrl, path=str(path), doc=doc)


def problem_from_recipe(recipe: dict) -> tuple[TuningProblem, dict]:
    t, r = recipe["tune"], recipe["roads"]
    car = VehicleParams.paper()
    ctrl_kw = dict(recipe["controller"])
    family = t["family"]
    controller = None
    if ctrl_kw:
        factory = {"skyhook": lambda **k: controllers.skyhook(**{"ideal": True, "u_max": 3000.0, "model": car, **k}),
                   "lqr": lambda **k: controllers.lqr(car, **k),
                   "psmc": lambda **k: controllers.psmc(car, **k), "passive": lambda **k: controllers.passive()}[family]
        try:
            controller = factory(**ctrl_kw)
        except (TypeError, ValueError) as e:
            raise recipe["doc"].error(("controller",), str(e)) from None
    problem = make_problem(family, t["parameters"], vehicle=car, controller=controller, weights=recipe["loss"],
                           road_class=r["road_class"], speeds=tuple(float(s) for s in r["speeds"]),
                           duration=float(r["duration"]), dt=float(r["dt"]), warmup=float(r["warmup"]),
                           batch=r["batch"], n_val=r["validation"], checkpoint_every=r["checkpoint_every"],
                           truncate=r["truncate"], seed=t["seed"])
    return problem, t


def run_recipe(path, out_dir, *, progress: bool = True) -> dict:
    """``jaxsusp tune FILE --out DIR``: tune, then write params JSON, loss curves and the table."""
    from . import plots

    recipe = load_recipe(path)
    problem, t = problem_from_recipe(recipe)
    os.makedirs(out_dir, exist_ok=True)
    res = tune(problem, t["steps"], out_dir, learning_rate=t["learning_rate"], mode=t["mode"],
               eval_every=t["eval_every"], progress=progress)
    tuned = {n: np.asarray(_get((res["vehicle"], res["controller"]), n)).tolist() for n in problem.names}
    start = {n: np.asarray(_get((problem.base_vehicle, problem.base_controller), n)).tolist() for n in problem.names}
    io.write_json_atomic(os.path.join(out_dir, "tuned_parameters.json"),
                         dict(recipe=recipe["tune"]["name"], family=problem.family, mode=res["mode"],
                              mode_timings=res["timings"], mode_note=res["mode_note"], start=start,
                              tuned=tuned, validation_before=res["before"], validation_after=res["after"],
                              versions=io.versions()))
    rows = [dict(metric=k, before=res["before"][k], after=res["after"][k],
                 ratio=(res["after"][k] / res["before"][k]) if res["before"][k] else math.nan)
            for k in ("loss", "heave_acc_wk_rms", "pitch_acc_we_rms", "roll_acc_we_rms", "heave_acc_rms",
                      "pitch_acc_rms", "roll_acc_rms", "susp_defl_peak", "tyre_load_ratio", "force_rms",
                      "travel_excess_rms") if k in res["after"]]
    io.write_csv_atomic(os.path.join(out_dir, "before_after.csv"), rows)
    io.write_text_atomic(os.path.join(out_dir, "before_after.md"),
                         io.markdown_table(rows, ["metric", "before", "after", "ratio"]) + "\n")
    hist = res["history"]
    fig = plots.loss_curves([h["step"] for h in hist], [h["train"] for h in hist],
                            [(h["step"], h["val"]) for h in hist if "val" in h],
                            title=f"{recipe['tune']['name']}: {problem.family}, tuning {', '.join(problem.names)}")
    io.save_figure_atomic(fig, os.path.join(out_dir, "loss_curves.png"))
    return res
