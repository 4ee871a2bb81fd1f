"""The controller interface: a parameter pytree with two pure methods, in the style of optax.

Every controller, built-in or a user's, is written the same way::

    import jax, jax.numpy as jnp
    from jaxsusp.controllers import Controller, param, static

    class Groundhook(Controller):
        gain: jax.Array = param(shape=(4,), doc="wheel damping per corner [N s/m]")
        u_max: jax.Array | None = param(None, shape=(), doc="force limit [N]")
        name = "groundhook"

        def update(self, state, obs):
            u = self.gain * obs.x.wheel_rate        # (4, B), batch-last; the wheel feels -U
            return u if self.u_max is None else jnp.clip(u, -self.u_max, self.u_max), state

Subclassing :class:`Controller` makes the class a frozen dataclass registered as a JAX pytree:
its :func:`param` fields are leaves (so ``jax.grad`` and ``jax.vmap`` reach them), its
:func:`static` fields are configuration compiled into the program. Every array field declares its
own shape per car (or takes it from its default), so leading axes are always batch axes. The rollout
calls, once per control period::

    state = controller.init(obs0)               # before the first step (default: no state)
    u, state = controller.update(state, obs)    # force held over the control period (ZOH)

Both are pure functions of their arguments. Arrays in the observation and in the state are
batch-last: physical axes first, one trailing batch axis (size 1 for a single car). A controller
knows the car only through its own fields (e.g. a nominal :class:`~jaxsusp.VehicleParams`) and
the functions of :mod:`jaxsusp.model`; it never sees the plant's parameters. ``prepare`` (a design
step run once per rollout) and ``validate`` (range checks of concrete values) are optional.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .. import _repr
from .._tree import check_fields, event_ndims, param, pytree_dataclass, static, to_batch_last
from ..model import CarState

__all__ = ["Observation", "Preview", "Controller", "param", "static", "check_controller", "Designed", "designed",
           "check_positive", "real_array", "check_model", "check_flag", "with_model_lag", "per_car"]


class Observation(NamedTuple):
    """What a controller measures at a control instant (full state feedback, as in the article).

    Attributes:
      t: time [s], a scalar.
      x: the car's state blocks (each with a trailing batch axis).
      q: road heights under the four wheels [m], shape (4, B).
      dt: the control period [s] (a static float): the sample time of discrete controller states.
      preview: for a controller that declares a :class:`Preview` of H control periods, the coming
        road heights under the four wheels [m], shape (H, 4, B): ``preview[j - 1, i]`` is wheel
        ``i``'s road at ``t + j dt`` (j = 1 .. H), as far as the preview's sources reach, and 0
        beyond; None for a controller without preview.
    """

    t: jax.Array
    x: CarState
    q: jax.Array
    dt: float
    preview: jax.Array | None = None


@dataclasses.dataclass(frozen=True)
class Preview:
    """A controller's road preview: which coming road heights the engine puts in ``obs.preview``.

    Static configuration (hashable, part of the compiled program), declared by a controller as a
    class attribute or a :func:`static` field named ``preview``. Wheel ``i``'s road at ``j``
    control periods ahead, ``j = 1 .. samples``, is handed where a source reaches it, at the
    road's speed ``v`` (a road stream's own, or ``simulate``'s ``speed`` for an array road):

    * ``lookahead = L`` [m]: a sensor ``L`` ahead of the front wheels sees the front wheels' road
      ``L / (v T)`` control periods of ``T`` ahead;
    * ``wheelbase``: the rear wheels' road is the front tracks' (the delayed layout only), known
      ``(a + b) / (v T)`` periods ahead (the whole periods of the rear wheels' delay), and with a
      sensor ``L / (v T)`` periods more.

    Args:
      samples: the horizon H, control periods ahead (>= 1).
      wheelbase: preview the rear wheels from the front tracks.
      lookahead: the sensor's distance ahead of the front wheels [m] (>= 0; 0: no sensor).
      noise: standard deviation of the measurement noise on every previewed height [m] (>= 0),
        drawn per wheel and road sample from the road's key (a road stream's, or ``simulate``'s
        ``preview_key`` for an array road), so the same key gives the same readings for any batch
        split or chunk length.

    Raises:
      ValueError: a field out of range, or no source (neither ``wheelbase`` nor ``lookahead``),
        naming the field.
      TypeError: a field of the wrong kind.
    """

    samples: int
    wheelbase: bool = False
    lookahead: float = 0.0
    noise: float = 0.0

    def __post_init__(self):
        import numpy as np

        s = self.samples
        if isinstance(s, (bool, np.bool_)) or not isinstance(s, (int, np.integer)) or s < 1:
            raise ValueError(f"Preview.samples = {s!r}; allowed: an integer >= 1 (control periods ahead)")
        if not isinstance(self.wheelbase, (bool, np.bool_)):
            raise TypeError(f"Preview.wheelbase = {self.wheelbase!r} must be a bool; allowed: True or False")
        for name in ("lookahead", "noise"):
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_, jax.core.Tracer)) or not isinstance(v, (int, float, np.integer,
                                                                                     np.floating)):
                raise TypeError(f"Preview.{name} = {v!r} must be a number [m] (static: a Python float)")
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"Preview.{name} = {v!r} is out of range; allowed: finite and >= 0 [m]")
        if not self.wheelbase and self.lookahead == 0:
            raise ValueError("Preview.lookahead = 0 and Preview.wheelbase = False: the preview has no source; "
                             "allowed: wheelbase=True (the rear wheels from the front tracks) and/or a "
                             "lookahead > 0 [m]")
        object.__setattr__(self, "samples", int(s))
        object.__setattr__(self, "wheelbase", bool(self.wheelbase))
        object.__setattr__(self, "lookahead", float(self.lookahead))
        object.__setattr__(self, "noise", float(self.noise))


class Controller:
    """Base class of every controller: subclass it, declare fields with :func:`param` and
    :func:`static`, and write :meth:`update` (and :meth:`init` for a controller with state).

    A subclass is made a frozen dataclass and a registered pytree when it is defined (no
    decorator to apply); its instances are immutable (:meth:`replace` gives a changed copy).
    It prints as one line, ``Skyhook(c_sky=3000 N s/m, u_max=3000 N, model: VehicleParams)``: its
    scalars' values with the unit in brackets of their ``doc``, its arrays' own shapes, its static
    fields that differ from their defaults, the batch shape where there is one (never an array's
    values); in Jupyter as a table of its fields. A ``__repr__`` of its own is kept.
    """

    #: display name used in tables and plots
    name: str = "controller"
    #: the road preview the engine hands ``update`` in ``obs.preview`` (a :class:`Preview`), or None:
    #: none, and ``obs.preview`` is None
    preview: Preview | None = None
    #: every array field must declare its own shape (see :func:`jaxsusp.controllers.param`)
    _require_field_shapes = True

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        own_repr = "__repr__" in cls.__dict__
        pytree_dataclass(cls)
        if not own_repr and "__repr__" in cls.__dict__:
            del cls.__repr__          # the dataclass's repr dumps every array: keep the inherited one-line one

    def __repr__(self) -> str:
        """One line: the class, its scalars' values and units, its arrays' shapes, its changed settings."""
        return _repr.one_line(self)

    def _repr_html_(self) -> str:
        """The parameters as a table (field, value or shape, unit, meaning), for Jupyter."""
        return _repr.html_table(self)

    def replace(self, **changes) -> "Controller":
        """A copy with the given fields replaced (the instance itself is immutable).

        Args:
          **changes: field name -> new value.

        Returns:
          The new controller.
        """
        return dataclasses.replace(self, **changes)

    def prepare(self) -> "Controller":
        """Design step: return a copy with derived quantities (gain matrices) filled in.

        The engine calls it once per rollout, inside the traced program (so gradients reach the
        design parameters) but outside the per-device part, where heavy linear algebra does not
        belong. Leaves are batch-last here, as in :meth:`init` and :meth:`update`.

        Returns:
          The prepared controller (``self`` where there is nothing to design).
        """
        return self

    def init(self, obs: Observation) -> Any:
        """Initial controller state.

        Args:
          obs: the observation at t = 0.

        Returns:
          The state, a pytree (possibly empty) of batch-last arrays.
        """
        return ()

    def update(self, state, obs: Observation):
        """One control period's force and the next controller state.

        Args:
          state: the controller state (:meth:`init`, or the previous update's).
          obs: the observation at this control instant.

        Returns:
          ``(u, state)``: the commanded actuator forces U_i [N], shape (4, B), held over the
          control period, and the next state.
        """
        raise NotImplementedError

    def validate(self) -> "Controller":
        """Check the concrete parameters (traced ones are skipped).

        Returns:
          ``self``.

        Raises:
          ValueError: naming any out-of-range concrete parameter.
        """
        return self


def check_controller(controller: Any, name: str = "controller") -> Controller:
    """Check that ``controller`` is a :class:`Controller` whose fields hold what they declare,
    then run its own :meth:`~Controller.validate`; nothing is compiled.

    Args:
      controller: the value to check.
      name: the argument's name, for the messages.

    Returns:
      ``controller``.

    Raises:
      TypeError: not an instance of a :class:`Controller` subclass (the message says how to
        write one), or a field holding something that is not an array.
      ValueError: an array whose shape contradicts its field's declared shape, naming the field,
        or a value the controller's ``validate`` refuses.
    """
    if isinstance(controller, type):
        raise TypeError(f"{name} = {controller.__name__} is a class, not a controller: pass an instance, "
                        f"e.g. {controller.__name__}(...) or a factory's result such as jaxsusp.controllers.passive()")
    if not isinstance(controller, Controller):
        raise TypeError(f"{name} = {controller!r:.60} ({type(controller).__name__}) is not a jaxsusp controller: "
                        f"subclass jaxsusp.controllers.Controller, declare its numbers with "
                        f"jaxsusp.controllers.param(shape=...) and write update(self, state, obs); "
                        f"or use a built-in such as jaxsusp.controllers.passive()")
    check_fields(controller, name, require_shapes=True)
    controller.validate()
    return controller


class Designed(Controller):
    """A controller whose design step has already run: ``prepare()`` is the identity, ``init`` and
    ``update`` are the inner controller's.

    For batches of many cars that share few designs: a Monte Carlo sweep designs each grid point
    once (:func:`designed`) and gathers the designs to its realisations, where the engine would
    otherwise redo the design per car (``per_car``: a Riccati solve per car, the most expensive
    part of a chunk of LQR cars). Its design is frozen: changing the inner controller's weights does not change its gain.
    """

    inner: Any = param(doc="the prepared controller (batch axes leading, as any controller's)")

    @property
    def name(self) -> str:
        return self.inner.name

    @property
    def preview(self) -> Preview | None:
        """The inner controller's road preview."""
        return self.inner.preview

    def prepare(self) -> "Designed":
        """The identity: the design has already run."""
        return self

    def init(self, obs: Observation):
        """The inner controller's :meth:`~Controller.init`."""
        return self.inner.init(obs)

    def update(self, state, obs: Observation):
        """The inner controller's :meth:`~Controller.update`."""
        return self.inner.update(state, obs)

    def validate(self) -> "Designed":
        """The inner controller's :meth:`~Controller.validate`; returns ``self``."""
        self.inner.validate()
        return self


def designed(controller: Controller) -> Designed:
    """``controller`` with its design step run once, as :class:`Designed`.

    Args:
      controller: a controller for one car (no batch axes).

    Returns:
      The designed controller, in the batch-leading layout of one car.
    """
    nds = event_ndims(controller)
    ready = _prepare_one(to_batch_last(controller, nds, ()))
    # back to the batch-leading layout of one car: the trailing size-1 batch axis dropped, and the
    # design's own fields (computed once, without a batch axis) as they are
    return Designed(jax.tree_util.tree_map(lambda a, nd: a[..., 0] if jnp.ndim(a) == nd + 1 else a,
                                           ready, event_ndims(ready)))


@jax.jit
def _prepare_one(controller):
    return controller.prepare()


def check_positive(owner: str, name: str, value, allow_zero: bool = False, allow_none: bool = False):
    """Raise ``ValueError`` if a concrete ``value`` is not > 0 (or >= 0); traced values pass.

    Args:
      owner: the controller's name, for the message.
      name: the parameter's name, for the message.
      value: a number or array, or None.
      allow_zero: accept 0 (check >= 0).
      allow_none: accept None.

    Raises:
      ValueError: a value not finite or out of range, or None where it is not allowed.
    """
    import numpy as np

    if value is None:
        if allow_none:
            return
        raise ValueError(f"{owner}.{name} is required")
    if isinstance(value, jax.core.Tracer):
        return
    v = np.asarray(value)
    bad = ~np.isfinite(v) | ((v < 0) if allow_zero else (v <= 0))
    if np.any(bad):
        rng = ">= 0" if allow_zero else "> 0"
        shown = f"{float(v.reshape(-1)[np.argmax(bad.reshape(-1))]):g}"
        raise ValueError(f"{owner}.{name} = {shown} is out of range; allowed: finite and {rng}")


def real_array(owner: str, name: str, value, dtype=None):
    """``value`` as a float array, after checking that it is made of real numbers.

    Args:
      owner: the controller's name, for the message.
      name: the parameter's name, for the message.
      value: a number or array of them (may be traced).
      dtype: float dtype of the result (default: JAX's default float).

    Returns:
      The array.

    Raises:
      TypeError: ``None``, strings, booleans or complex numbers, naming ``{owner}.{name}``
        (instead of an error from inside ``jnp.asarray`` or a silent cast).
    """
    dtype = jnp.result_type(float) if dtype is None else dtype
    if isinstance(value, jax.core.Tracer):
        return jnp.asarray(value, dtype=dtype)
    import numpy as np

    try:
        kind = np.asarray(value).dtype.kind
    except (TypeError, ValueError):
        kind = "O"
    if value is None or kind not in "iuf":
        what = {"b": "booleans", "c": "complex", "U": "a string", "S": "bytes"}.get(kind, type(value).__name__)
        raise TypeError(f"{owner}.{name} = {value!r} ({what}) must be a real number or an array of real numbers")
    return jnp.asarray(value, dtype=dtype)


def check_model(owner: str, model, name: str = "model"):
    """Check that ``model`` is a :class:`~jaxsusp.VehicleParams`.

    Args:
      owner: the controller's name, for the message.
      model: the value to check.
      name: the parameter's name, for the message.

    Returns:
      ``model``.

    Raises:
      TypeError: ``model`` is not a ``VehicleParams``.
    """
    from ..params import VehicleParams

    if not isinstance(model, VehicleParams):
        raise TypeError(f"{owner} {name} = {model!r:.60} must be a jaxsusp.VehicleParams, e.g. VehicleParams.paper()")
    return model


def check_flag(owner: str, name: str, value) -> bool:
    """Check that ``value`` is a bool (``'False'`` is truthy: never guess).

    Args:
      owner: the controller's name, for the message.
      name: the parameter's name, for the message.
      value: the value to check.

    Returns:
      ``value`` as a bool.

    Raises:
      TypeError: ``value`` is not a bool.
    """
    import numpy as np

    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{owner}.{name} = {value!r} must be a bool; allowed: True or False")
    return bool(value)


def with_model_lag(owner: str, model, model_actuator_tau):
    """The design model with the actuator lag a controller's design assumes.

    Args:
      owner: the controller's name, for the message.
      model: the design car.
      model_actuator_tau: ``"car"`` keeps ``model.actuator_tau`` (the car's own lag); ``None``
        designs for an ideal actuator; a number >= 0 [s] is the lag assumed (0: the ideal
        design, as a traced value).

    Returns:
      The design car with that lag.

    Raises:
      ValueError: a string other than ``"car"``, or a negative or non-finite number, naming
        ``{owner}.model_actuator_tau``.
      TypeError: a value that is not a real number.
    """
    if isinstance(model_actuator_tau, str):
        if model_actuator_tau == "car":
            return model
        raise ValueError(f"{owner}.model_actuator_tau = {model_actuator_tau!r}; allowed: 'car' (the car's own lag), "
                         f"None (ideal actuators) or a number of seconds >= 0")
    tau = None if model_actuator_tau is None else real_array(owner, "model_actuator_tau", model_actuator_tau)
    check_positive(owner, "model_actuator_tau", tau, allow_zero=True, allow_none=True)
    return model.replace(actuator_tau=tau)


def per_car(fn, *trees):
    """Evaluate ``fn`` once per car on batch-last parameter trees, returning a batch-last result.

    For design computations (gain matrices, Riccati solutions) that need per-car linear algebra:
    every leaf's trailing axis (size 1 or B) is the car index. With no batched leaf ``fn`` runs
    once and its result keeps no batch axis (so it multiplies batch-last signals as a plain
    matrix); otherwise ``fn`` is vmapped over the B cars and the batch axis is put last.

    Args:
      fn: the per-car computation, on unbatched leaves.
      *trees: batch-last parameter trees (every leaf's trailing axis of size 1 or B).

    Returns:
      ``fn``'s result, with the batch axis last (none where no leaf is batched).
    """
    leaves = jax.tree_util.tree_leaves(trees)
    size = max([int(jnp.shape(l)[-1]) for l in leaves if jnp.ndim(l)] + [1])
    if size == 1:
        return fn(*jax.tree_util.tree_map(lambda l: l[..., 0] if jnp.ndim(l) else l, trees))
    first = jax.tree_util.tree_map(
        lambda l: jnp.moveaxis(jnp.broadcast_to(l, l.shape[:-1] + (size,)), -1, 0) if jnp.ndim(l) else
        jnp.broadcast_to(l, (size,)), trees)
    out = jax.vmap(fn)(*first)
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1), out)
