"""The tuning loss: the roads of a step, the rollout's metrics, the loss and its gradient.

The loss (dimensionless, 1 for the passive car with unit weights)::

    L = sum_a w_a * a_w,rms / a_w,rms(passive)          a = heave (Wk), pitch, roll (We)
        + w_travel * (travel_excess_rms / limit)^2 * 1e2
        + w_tyre   * (0.002 softplus((tyre_load_ratio - bound) / 0.002) / bound)^2 * 1e2
        + w_force  * (force_excess_rms / force_limit)^2 * 1e2
        + w_force_rate * (0.01 F softplus((force_rate_rms - F) / (0.01 F)) / F)^2 * 1e2,  F = force_rate_limit

with the smooth excess measures of :func:`jaxsusp.streaming.streaming_summary`. With plant
variants, each road's comfort terms are normalised by the passive car of its own variant, so the
loss is the average over plants of each plant's own comfort ratio plus the penalties.
"""

from __future__ import annotations

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from .. import controllers, road
from ..simulate import simulate_metrics
from .problem import COMFORT_METRICS, TuningProblem, plant, road_cells, variant_cells
from .transforms import apply

__all__ = ["validation_key", "training_key", "draw_roads", "evaluate", "loss_from_metrics", "loss_and_metrics",
           "gradient", "passive_reference"]

def validation_key(problem):
    """The PRNG key of the problem's held-out roads (the same for every step and every run of a seed).

    Args:
        problem: the tuning problem (its seed).

    Returns:
        A JAX PRNG key.
    """
    return jax.random.fold_in(jax.random.PRNGKey(problem.seed), 2 ** 31 - 1)


def training_key(problem, step):
    """The PRNG key of the training roads of optimiser step ``step``.

    Args:
        problem: the tuning problem (its seed; with ``fixed_roads`` every step gets step 0's key).
        step: the optimiser step, from 0.

    Returns:
        A JAX PRNG key.
    """
    step = 0 if problem.fixed_roads else step
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(problem.seed), 1), step)


def draw_roads(problem: TuningProblem, key, n: int, with_scale: bool = True):
    """``n`` fresh roads over the problem's speeds and plant variants, and their passive reference.

    The roads are generated inside the rollout, split as :func:`~jaxsusp.tuning.problem.road_cells`;
    the passive reference of each road's speed and variant is the loss's normalisation.

    Args:
        problem: the tuning problem (with its ``reference`` where ``with_scale``).
        key: a JAX PRNG key.
        n: the number of roads.
        with_scale: return the passive reference; else the cells of the roads.

    Returns:
        ``(stream, scale)``: the road stream and ``{axis: (n,) reference}`` for heave, pitch and
        roll; without ``with_scale``, ``(stream, (speeds, variant))``.
    """
    keys = jax.random.split(key, n)
    speeds, variant = road_cells(problem, n)
    car = plant(problem, problem.base_vehicle, n)
    wheelbase = np.asarray(car.a + car.b, float)
    stream = road.iso8608_stream(keys, problem.road_class, speeds, problem.duration, problem.dt,
                                 wheelbase=wheelbase if wheelbase.ndim else float(wheelbase))
    if not with_scale:
        return stream, (speeds, variant)
    ref = problem.reference
    pick = (lambda r, s, j: r[float(s)][j]) if problem.variants else (lambda r, s, j: r[float(s)])  # noqa: E731
    scale = {a: jnp.asarray([pick(ref[a], s, j) for s, j in zip(speeds, variant)]) for a in ("heave", "pitch", "roll")}
    return stream, scale


def evaluate(problem: TuningProblem, vehicle, ctrl, stream, engine: str = "auto"):
    """Streaming metrics of (vehicle, controller) on ``stream``'s roads, each driven by its plant variant.

    Args:
        problem: the tuning problem (its time step, warm-up, chunking and limits).
        vehicle: the nominal car (its variants per road from :func:`~jaxsusp.tuning.problem.plant`).
        ctrl: the controller.
        stream: the roads (:func:`draw_roads`).
        engine: as :func:`~jaxsusp.simulate_metrics`'s (values and reverse-mode derivatives on the
            native kernel where it can run them).

    Returns:
        ``{metric: (n,) array}``, one value per road.
    """
    car = plant(problem, vehicle, int(stream.speed.shape[0]))
    # allow_long: the run's whole work is checked against the limit before it starts
    return simulate_metrics(car, ctrl, stream, problem.dt, warmup=problem.warmup, bands=(), allow_long=True,
                            checkpoint_every=problem.checkpoint_every, truncate=problem.truncate,
                            travel_limit=problem.weights.travel_limit,
                            force_limit=problem.weights.force_limit, engine=engine)


def loss_from_metrics(problem: TuningProblem, m: dict, scale: dict) -> jax.Array:
    """The loss of the module docstring, averaged over the roads.

    Args:
        problem: its weights and limits are the loss's.
        m: the streaming metrics of each road (:func:`evaluate`), (n,) arrays.
        scale: the passive reference of each road per comfort axis (:func:`draw_roads`), (n,) arrays.

    Returns:
        The loss, a dimensionless scalar.
    """
    w = problem.weights
    comfort = (w.heave * m["heave_acc_wk_rms"] / scale["heave"] + w.pitch * m["pitch_acc_we_rms"] / scale["pitch"]
               + w.roll * m["roll_acc_we_rms"] / scale["roll"])
    travel = w.travel * 1e2 * (m["travel_excess_rms"] / w.travel_limit) ** 2
    # softplus with a 0.002 corner: the excess over the bound, smooth where it starts
    tyre_excess = 0.002 * jax.nn.softplus((m["tyre_load_ratio"] - w.tyre_bound) / 0.002)
    tyre = w.tyre * 1e2 * (tyre_excess / w.tyre_bound) ** 2
    force = w.force * 1e2 * (m["force_excess_rms"] / w.force_limit) ** 2
    # the force an actuator of finite bandwidth can follow: RMS rate over its bound, smooth (1 % corner)
    corner = 0.01 * w.force_rate_limit
    rate_excess = corner * jax.nn.softplus((m["force_rate_rms"] - w.force_rate_limit) / corner)
    rate = w.force_rate * 1e2 * (rate_excess / w.force_rate_limit) ** 2
    return jnp.mean(comfort + travel + tyre + force + rate)


def loss_and_metrics(problem: TuningProblem, raw: dict, stream, scale, engine: str = "auto"):
    """The loss at the raw variables ``raw`` on ``stream``'s roads, and the metrics it was computed from.

    Args:
        problem: the tuning problem.
        raw: the unconstrained variables (:mod:`~jaxsusp.tuning.transforms`).
        stream: the roads (:func:`draw_roads`).
        scale: their passive reference per comfort axis.
        engine: as :func:`evaluate`'s.

    Returns:
        ``(loss, metrics)``: the scalar loss and ``{metric: (n,) array}``.
    """
    vehicle, ctrl = apply(problem, raw)
    m = evaluate(problem, vehicle, ctrl, stream, engine)
    return loss_from_metrics(problem, m, scale), m


def gradient(problem: TuningProblem, raw: dict, stream, scale, mode: str = "reverse", engine: str = "auto"):
    """The loss and its gradient with respect to ``raw``, by reverse or forward mode.

    Forward mode pushes one tangent per tuned scalar through the rollout beside a single primal
    pass: no stored trajectory, at the cost of one pass plus one tangent pass per scalar. On the
    native kernel (``engine`` ``"auto"`` where it runs) reverse mode is the kernel's own adjoint
    (checkpoints every ``native.ADJOINT_CHECKPOINT`` samples) and forward mode the XLA engine's JVP;
    with ``"xla"`` both are the XLA engine's (reverse mode through its checkpointed scan).

    Args:
        problem: the tuning problem.
        raw: the unconstrained variables.
        stream: the roads (:func:`draw_roads`).
        scale: their passive reference per comfort axis.
        mode: ``"reverse"`` or ``"forward"``.
        engine: as :func:`evaluate`'s.

    Returns:
        ``(loss, grad)``: the scalar loss and ``{name: array}`` of ``raw``'s structure.

    Raises:
        ValueError: an unknown ``mode``.
    """
    f = lambda r: loss_and_metrics(problem, r, stream, scale, engine)[0]  # noqa: E731
    if mode == "reverse":
        return jax.value_and_grad(f)(raw)
    if mode == "forward":
        flat, unravel = jax.flatten_util.ravel_pytree(raw)
        g = lambda v: f(unravel(v))  # noqa: E731
        # vmap of jvp over the basis tangents, the primal unbatched: the loss is computed once, where
        # ``g(flat)`` beside ``jacfwd(g)`` computes it twice
        value, jac = jax.vmap(lambda t: jax.jvp(g, (flat,), (t,)), out_axes=(None, 0))(
            jnp.eye(flat.size, dtype=flat.dtype))
        return value, unravel(jac)
    raise ValueError(f"mode = {mode!r}; allowed: 'reverse', 'forward' or 'auto'")


def passive_reference(problem: TuningProblem) -> dict:
    """The passive car's ISO-weighted comfort on the problem's held-out roads: the loss's normalisation.

    Args:
        problem: the tuning problem (checked).

    Returns:
        ``{axis: {speed: value}}`` for heave, pitch and roll [m/s^2, rad/s^2], and
        ``{axis: {speed: (value per variant)}}`` with plant variants.
    """
    stream, (speeds, variant) = draw_roads(problem, validation_key(problem), problem.n_val, with_scale=False)
    m = evaluate(problem, problem.base_vehicle, controllers.passive(), stream)
    out, n_var = {}, len(variant_cells(problem))
    for a, k in COMFORT_METRICS:
        v = np.asarray(m[k])
        per_cell = {float(s): tuple(float(np.mean(v[(speeds == s) & (variant == j)])) for j in range(n_var))
                    for s in problem.speeds}
        out[a] = per_cell if problem.variants else {s: c[0] for s, c in per_cell.items()}
    return out
