"""Building a tuning problem: checked, then given the passive reference that normalises its loss."""

from __future__ import annotations

import dataclasses

from ..params import VehicleParams
from .checks import check_problem
from .loss import passive_reference
from .problem import FAMILIES, TUNABLE, LossWeights, TuningProblem, is_kind, start_controller

__all__ = ["make_problem"]

def make_problem(family: str, names=None, *, vehicle: VehicleParams | None = None, controller=None,
                 weights: LossWeights | None = None, base_dir=None, **kw) -> TuningProblem:
    """A checked :class:`~jaxsusp.tuning.problem.TuningProblem` with its passive reference.

    Everything is validated before the reference is compiled; the passive car's weighted RMS at
    each speed (on the held-out roads) normalises the comfort terms of the loss.

    Args:
        family: the controller's kind: one of :data:`~jaxsusp.tuning.problem.FAMILIES`, or a user's
            import path ``"package.module:factory"`` (:func:`jaxsusp.controllers.make`).
        names: the tuned parameters (default: the family's first in
            :data:`~jaxsusp.tuning.problem.TUNABLE`; required for a user's kind: any of
            :func:`~jaxsusp.tuning.problem.tunable_names`).
        vehicle: the plant (default :meth:`VehicleParams.paper`).
        controller: the start (default ``make(family, vehicle)``, :func:`jaxsusp.controllers.make`:
            the defaults of docs/controllers.md).
        weights: the loss weights and limits (default :class:`~jaxsusp.tuning.problem.LossWeights`).
        base_dir: the folder a user's kind is looked up in first (without ``controller``).
        **kw: the other fields of :class:`~jaxsusp.tuning.problem.TuningProblem` (roads, time step,
            batch, validation roads, seed, variants, ...).

    Returns:
        The problem, its ``reference`` set.

    Raises:
        ValueError: a parameter out of range (named).
        TypeError: ``names`` or ``speeds`` not a sequence, or a controller of another family.
        jaxsusp.limits.LimitError: a size beyond the machine's memory or the allowed ranges.
    """
    if not is_kind(family):
        raise ValueError(f"family = {family!r}; allowed: {', '.join(FAMILIES)}, or a user's import path "
                         f"'package.module:factory'")
    if names is None and family not in FAMILIES:
        raise ValueError(f"names is required for the user's kind {family!r}; allowed: dotted paths to the "
                         f"controller's array leaves, or vehicle.<field>")
    vehicle = VehicleParams.paper() if vehicle is None else vehicle
    controller = start_controller(family, vehicle, base_dir=base_dir) if controller is None else controller
    if isinstance(names, str):       # tuple("c_sky") would be its letters
        raise TypeError(f"names = {names!r} must be a sequence of parameter names, e.g. [{names!r}]")
    if not isinstance(kw.get("speeds", ()), (tuple, list)):
        raise TypeError(f"speeds = {kw['speeds']!r} must be a sequence of speeds [m/s], e.g. ({kw['speeds']!r},)")
    kw = {k: tuple(v) if k == "speeds" else v for k, v in kw.items()}
    names = TUNABLE[family][:1] if names is None else tuple(names)
    problem = TuningProblem(family=family, names=names, base_vehicle=vehicle, base_controller=controller,
                            weights=LossWeights() if weights is None else weights, **kw)
    check_problem(problem)
    return dataclasses.replace(problem, reference=passive_reference(problem))
