"""What a tuning run is: its problem, loss weights, errors, starting controllers and how its roads split into cells.

A :class:`TuningProblem` names a controller kind (a built-in family, or a user's factory by its
import path, :func:`jaxsusp.controllers.make`), the parameters to tune, the loss weights
(:class:`LossWeights`, the loss of :mod:`jaxsusp.tuning.loss`) and the roads: every optimiser step
draws fresh ISO 8608 realisations at several speeds, and a fixed held-out set is evaluated every
few steps. Robust tuning: ``variants`` varies the plant - any :class:`~jaxsusp.VehicleParams` leaf,
a list of values each - while the controller keeps its design for the nominal car; every
combination of the values (:func:`variant_cells`) drives an equal share of each speed's roads
(:func:`road_cells`), training and validation alike.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._tree import param, pytree_dataclass, static
from ..controllers.make import is_import_path, make
from ..params import VehicleParams

__all__ = ["COMFORT_METRICS", "FAMILIES", "TUNABLE", "VEHICLE_TUNABLE", "TuningError", "NonFiniteError",
           "RisingLossWarning", "LossWeights", "TuningProblem", "parameter_value", "flat_names", "flat_values",
           "start_controller",
           "tunable_names", "controller_leaf_paths", "road_speeds", "variant_cells", "road_cells", "plant"]

#: the comfort axes of the loss and the ISO 2631 weighted metric of each
COMFORT_METRICS = (("heave", "heave_acc_wk_rms"), ("pitch", "pitch_acc_we_rms"), ("roll", "roll_acc_we_rms"))
#: the controller families that can be tuned
FAMILIES = ("passive", "skyhook", "lqr", "psmc", "preview_lqr", "policy")
#: tunable names per family (``vehicle.<field>`` tunes the passive car itself)
TUNABLE = {
    "passive": ("vehicle.c1", "vehicle.c2", "vehicle.c3", "vehicle.ks", "vehicle.arb_front", "vehicle.arb_rear"),
    "skyhook": ("c_sky", "vehicle.c1"),
    "lqr": ("w_acc", "w_defl", "w_tyre", "w_force"),
    "psmc": ("k1", "k0", "T", "Q", "R", "eta", "eps", "rate", "centres", "widths", "ref_hz", "groundhook"),
    "preview_lqr": ("w_acc", "w_defl", "w_tyre", "w_force"),
    "policy": ("weights",),
}
#: the plant's tunable fields beside a user's controller (an import-path kind)
VEHICLE_TUNABLE = ("vehicle.c1", "vehicle.c2", "vehicle.c3", "vehicle.ks")


class TuningError(ValueError):
    """A tuning run that cannot go on (the message names the step); a ``ValueError``, so the
    command line prints it as one line."""


class NonFiniteError(TuningError, FloatingPointError):
    """A non-finite loss or gradient (also a ``FloatingPointError``, as it was before)."""


class RisingLossWarning(UserWarning):
    """The validation loss rose for ``patience`` evaluations in a row, or tuning ended above its start."""


@pytree_dataclass
class LossWeights:
    """Weights of the loss terms and the limits they protect (the loss of :mod:`jaxsusp.tuning.loss`).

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
    # appended (the identity order above): off by default, so the losses before it are unchanged
    force_rate: float = param(0.0)
    force_rate_limit: float = param(1e5, doc="bound on the RMS force rate force_rate_rms [N/s] (actuator bandwidth)")


@dataclasses.dataclass(frozen=True)
class TuningProblem:
    """Everything that defines a tuning run (static: part of the compiled programs)."""

    family: str                       #: the controller's kind: a built-in family, or a user's import path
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
    #: steps per checkpointed chunk of the XLA engine's scan: smaller chunks hold less each and store more
    #: boundaries (docs/tuning.md, "Checkpointing of the scan, and truncation")
    checkpoint_every: int = 200
    truncate: bool = False
    fixed_roads: bool = False         #: every step on the same training roads (deterministic descent)
    seed: int = 0
    #: passive weighted RMS: {axis: {speed: value}}, and {axis: {speed: (value per variant)}} with variants
    reference: dict = dataclasses.field(default_factory=dict)
    #: plant variants (robust tuning): ((VehicleParams field, (value, ...)), ...); the plant runs
    #: every combination (:func:`variant_cells`), each on an equal share of each speed's roads
    variants: tuple = ()

    def __hash__(self):
        return hash((self.family, self.names, self.speeds, self.duration, self.dt, self.batch, self.seed,
                     self.variants))


def parameter_value(pair, name: str):
    """The current value of a tunable parameter.

    Args:
        pair: ``(vehicle, controller)``.
        name: a name of :data:`TUNABLE` (``vehicle.<field>`` for a field of the vehicle), or a
            dotted path to an array leaf of the controller (``"gain"``, ``"model.c1"``).

    Returns:
        The parameter's value (a leaf of the vehicle or the controller, any shape).
    """
    vehicle, ctrl = pair
    if name.startswith("vehicle."):
        return getattr(vehicle, name.split(".", 1)[1])
    for part in name.split("."):
        ctrl = getattr(ctrl, part)
    return ctrl


def flat_names(name: str, shape) -> list[str]:
    """The names of a tuned parameter's scalars, row-major: ``c_sky``; ``k1[0]``, ``k1[1]``, ...;
    ``centres[0][1][4]`` (one index in brackets per axis: no comma, so that the names are plain CSV).

    Args:
        name: the tuned parameter's name.
        shape: its shape.

    Returns:
        One name per scalar (``[name]`` for a scalar).
    """
    return [name + "".join(f"[{i}]" for i in index) for index in np.ndindex(*tuple(shape))]


def flat_values(pair, names) -> dict:
    """Every scalar of the tuned parameters, by its :func:`flat_names` name.

    Args:
        pair: ``(vehicle, controller)`` (concrete).
        names: the tuned parameters' names.

    Returns:
        ``{flat name: float}``, in the order of ``names``, each row-major.
    """
    out = {}
    for name in names:
        value = np.asarray(parameter_value(pair, name), float)
        out.update(zip(flat_names(name, value.shape), value.reshape(-1).tolist()))
    return out


def controller_leaf_paths(controller) -> tuple:
    """The dotted paths of a controller's array leaves, the names a user's kind may tune.

    Static fields, fields that are None and nested non-dataclass containers are left out; nested
    parameter dataclasses (a model car) are walked (``"model.c1"``).

    Args:
        controller: the controller.

    Returns:
        The paths, in field order.
    """
    paths = []
    for f in dataclasses.fields(controller) if dataclasses.is_dataclass(controller) else ():
        if f.metadata.get("static", False):
            continue
        value = getattr(controller, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            paths += [f"{f.name}.{p}" for p in controller_leaf_paths(value)]
        elif isinstance(value, (jax.Array, np.ndarray, float, int)) and not isinstance(value, bool):
            paths.append(f.name)
    return tuple(paths)


def tunable_names(kind: str, controller=None) -> tuple:
    """The parameters a problem of ``kind`` may tune.

    Args:
        kind: a built-in family (its :data:`TUNABLE` names) or a user's import path.
        controller: a user's kind's start controller (its array leaves, :func:`controller_leaf_paths`).

    Returns:
        The names: a user's kind's are :data:`VEHICLE_TUNABLE` and the controller's leaf paths.
    """
    if kind in TUNABLE:
        return TUNABLE[kind]
    return VEHICLE_TUNABLE + (controller_leaf_paths(controller) if controller is not None else ())


def start_controller(family: str, vehicle: VehicleParams | None = None, *, base_dir=None, **options):
    """The starting controller of ``family`` for the plant ``vehicle``: :func:`jaxsusp.controllers.make`.

    ``make(family, vehicle, base_dir=base_dir, **options)``, the defaults of every job (the table of
    docs/controllers.md; a recipe's ``[controller]`` table is ``options``).

    Args:
        family: the kind: one of :data:`FAMILIES` or a user's import path ``"package.module:factory"``.
        vehicle: the plant (default :meth:`VehicleParams.paper`).
        base_dir: the folder a user's import path is looked up in first.
        **options: keyword arguments of the kind's factory.

    Returns:
        The controller.

    Raises:
        ValueError: an unknown kind, or an option the built-in factory does not have (named).
        TypeError: a user's factory's own error for an option it does not take, or its result
            not a controller.
    """
    return make(family, vehicle, base_dir=base_dir, **options)


def is_kind(kind) -> bool:
    """Whether ``kind`` names a tunable controller: one of :data:`FAMILIES` or an import path.

    Args:
        kind: the kind, any value.

    Returns:
        True for a family or a string of the form ``"package.module:factory"``.
    """
    return kind in FAMILIES or is_import_path(kind)


def road_speeds(speeds, n: int) -> np.ndarray:
    """The speed of each of ``n`` roads: ``speeds`` in blocks as even as possible.

    The first ``n mod len(speeds)`` speeds get one road more; equal blocks when ``n`` is a multiple.

    Args:
        speeds: the speeds [m/s].
        n: the number of roads.

    Returns:
        (n,) speeds [m/s].
    """
    k = len(speeds)
    return np.repeat(np.asarray(speeds, float), [n // k + (i < n % k) for i in range(k)])


def variant_cells(problem: TuningProblem) -> list[dict]:
    """The plant variants' combinations in order (the last field varies fastest).

    Args:
        problem: the tuning problem.

    Returns:
        ``{field: value}`` per combination; one empty combination where the problem has no variants.
    """
    fields = [k for k, _ in problem.variants]
    return [dict(zip(fields, values)) for values in itertools.product(*(v for _, v in problem.variants))]


def road_cells(problem: TuningProblem, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The speed and the plant variant of each of ``n`` roads.

    The (speed, variant) cells in blocks as even as possible, as :func:`road_speeds`; without
    variants the speeds are exactly ``road_speeds(problem.speeds, n)``.

    Args:
        problem: the tuning problem.
        n: the number of roads.

    Returns:
        ``(speeds, variant)``: (n,) speeds [m/s] and (n,) indices into :func:`variant_cells`.
    """
    n_var = len(variant_cells(problem))
    cell = road_speeds(tuple(range(len(problem.speeds) * n_var)), n).astype(int)
    return np.asarray(problem.speeds, float)[cell // n_var], cell % n_var


def plant(problem: TuningProblem, vehicle, n: int):
    """The plant of each of ``n`` roads.

    Args:
        problem: the tuning problem.
        vehicle: the nominal car.
        n: the number of roads.

    Returns:
        ``vehicle`` with the variant fields of :func:`road_cells` as (n,) leaves (``vehicle`` itself
        without variants).
    """
    if not problem.variants:
        return vehicle
    cells, (_, variant) = variant_cells(problem), road_cells(problem, n)
    dtype = jnp.result_type(vehicle.m)
    return vehicle.replace(**{k: jnp.asarray(np.array([cells[j][k] for j in variant]), dtype)
                              for k, _ in problem.variants})
