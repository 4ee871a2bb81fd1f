"""A learned policy: a multilayer perceptron from the measured state to the four actuator forces.

The network, with ``h_0`` the features of the observation (:meth:`Policy.features`)::

    h_l = tanh(W_l h_{l-1} + b_l),   l = 1 .. L          (the hidden layers, widths ``hidden``)
    U   = u_max tanh(W_o h_L + b_o)                        (four forces, smoothly saturated at u_max)

**Features** (16 per car, every one a deviation from static equilibrium and independent of the road's
absolute height, as the car's forces are), per corner i, each divided by a scale of the controller's
car ``model`` (:func:`feature_scales`):

* the suspension deflection ``d_i = z_i - zu_i`` per the tyre's static deflection ``F_s / k_t``;
* the tyre deflection ``zu_i - q_i`` per a third of it, ``F_s / (3 k_t)`` (the road-holding bound:
  the feature is the dynamic tyre load over a third of the static load);
* the body corner's vertical velocity ``dz_i`` per ``F_s / k_t`` times the quarter car's body
  frequency ``sqrt(k_s k_t / (k_s + k_t) / m_s)`` (``m_s = F_s / g - m_u``, the sprung mass of the corner);
* the wheel's vertical velocity ``dzu_i`` per ``F_s / (3 k_t)`` times the wheel-hop frequency
  ``sqrt((k_s + k_t) / m_u)``.

The scales make the features of order one on the usual roads (class C at 20 m/s, say). The features
are the network's only view of the observation.

**Preview** (:class:`PreviewPolicy`, built by :func:`policy` with a ``lookahead`` or ``wheelbase``):
the coming road joins the input after the 16 state features, wheel by wheel (FL, FR, RL, RR), as
the road ``j`` control periods ahead less the road under the wheel now, per the tyre's static
deflection ``F_s / k_t``: ``(q_i[k + j] - q_i[k]) / (F_s / k_t)``, again independent of the road's
absolute height. Not every sample: one every ``preview_spacing`` metres of road (every
``s = round(preview_spacing / (v T))`` periods at the design speed ``v`` and control period ``T``),
``j = s, 2 s, ..`` as far as the wheel's preview reaches (:func:`~jaxsusp.controllers.preview_lqr.
preview_horizons`): a 5 m look-ahead at 20 m/s, 1 ms and the default 0.25 m gives 19 inputs per front
wheel, and with the wheelbase preview of the article's car 31 per rear wheel.
:attr:`Policy.n_inputs` counts them (:attr:`PreviewPolicy.taps` lists the ``j``).

**Weights**: one flat vector, an ordinary array leaf (so tuning, ``vmap``, checkpoints and the JSON of
a tuned run hold it as every other parameter), layer by layer, each layer's ``W`` (row-major, shape
(width, inputs)) then its ``b`` (:func:`layer_shapes`; :meth:`Policy.layers` gives the (W, b) pairs).
:func:`init_weights` draws them from a PRNG key: LeCun-normal hidden layers (``W ~ N(0, 1 / fan_in)``,
``b = 0``) and an output layer ``output_scale`` times smaller, so that the untrained policy commands
forces of a few tens of newtons: it starts close to the passive car.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .._math import matvec
from .._tree import pytree_dataclass
from ..model import car_matrices, corner_heights
from ..params import VehicleParams
from .base import Controller, Observation, Preview, check_flag, check_model, check_positive, real_array, param, static
from .preview_lqr import check_preview_numbers, preview_horizons

__all__ = ["Policy", "PreviewPolicy", "Dense", "policy", "preview_taps", "N_FEATURES", "N_OUTPUTS", "feature_scales", "layer_shapes", "weight_count",
           "init_weights"]

#: the features of the state per car: four per corner (:meth:`Policy.features`)
N_FEATURES = 16
#: the network's outputs: one force per corner
N_OUTPUTS = 4
#: road [m] between two of the preview's inputs per wheel, by default
PREVIEW_SPACING = 0.25


def feature_scales(model: VehicleParams):
    """The scales the features are divided by, from the controller's car (this module's docstring).

    Args:
      model: the controller's car (scalar or batch-last leaves).

    Returns:
      ``(deflection, tyre, body_velocity, wheel_velocity)``: four (4, ...) arrays, per corner, [m],
      [m], [m/s], [m/s].
    """
    load = model.static_wheel_load()
    tyre = load / (3.0 * model.kt)
    deflection = 3.0 * tyre
    sprung = load / model.g - model.mu
    body_frequency = jnp.sqrt(model.ks * model.kt / (model.ks + model.kt) / sprung)
    wheel_frequency = jnp.sqrt((model.ks + model.kt) / model.mu)
    return deflection, tyre, deflection * body_frequency, tyre * wheel_frequency


def layer_shapes(n_inputs: int, hidden: tuple) -> list:
    """The shapes of the network's layers, in the order of the flat weight vector.

    Args:
      n_inputs: the features per car.
      hidden: the hidden layers' widths.

    Returns:
      ``[((width, inputs), (width,)), ...]``: each layer's W and b, the output layer (4 wide) last.
    """
    sizes = (int(n_inputs),) + tuple(int(h) for h in hidden) + (N_OUTPUTS,)
    return [((n_out, n_in), (n_out,)) for n_in, n_out in zip(sizes[:-1], sizes[1:])]


def weight_count(n_inputs: int, hidden: tuple) -> int:
    """The length of the flat weight vector.

    Args:
      n_inputs: the features per car.
      hidden: the hidden layers' widths.

    Returns:
      The number of weights and biases.
    """
    return sum(math.prod(w) + math.prod(b) for w, b in layer_shapes(n_inputs, hidden))


def init_weights(key, n_inputs: int, hidden: tuple, output_scale: float = 0.01, dtype=None) -> jax.Array:
    """A deterministic start of the weights: LeCun-normal hidden layers, a small output layer, zero biases.

    Args:
      key: a JAX PRNG key.
      n_inputs: the features per car.
      hidden: the hidden layers' widths.
      output_scale: the output layer's weights relative to LeCun's ``1 / sqrt(fan_in)`` (small: the
        untrained policy is close to passive).
      dtype: float dtype (default: JAX's default float).

    Returns:
      The flat weight vector, shape (:func:`weight_count`,).
    """
    dtype = jnp.dtype(jnp.result_type(float) if dtype is None else dtype)
    return _init_weights(key, jnp.asarray(output_scale, dtype), n_inputs=int(n_inputs),
                         hidden=tuple(int(h) for h in hidden), dtype=dtype)


@functools.partial(jax.jit, static_argnames=("n_inputs", "hidden", "dtype"))
def _init_weights(key, output_scale, *, n_inputs, hidden, dtype):
    """:func:`init_weights`, compiled once per layout: one draw of N(0, 1) for every W, scaled per layer."""
    shapes = layer_shapes(n_inputs, hidden)
    normal = jax.random.normal(key, (sum(math.prod(w) for w, _ in shapes),), dtype)
    parts, start = [], 0
    for i, ((n_out, n_in), _) in enumerate(shapes):
        gain = output_scale if i == len(shapes) - 1 else 1.0
        parts += [gain * normal[start:start + n_out * n_in] / math.sqrt(n_in), jnp.zeros((n_out,), dtype)]
        start += n_out * n_in
    return jnp.concatenate(parts)


@pytree_dataclass
class Dense:
    """One layer of the network, read from the flat weights by :meth:`Policy.prepare` (batch-last there)."""

    W: jax.Array = param(shape=(None, None), doc="weights (width, inputs)")
    b: jax.Array = param(shape=(None,), doc="biases (width,)")


def _unravel(weights, n_inputs: int, hidden: tuple) -> tuple:
    """The layers of a flat weight vector whose layout is batch-last, (P, B) or (P, 1): W (out, in)
    where one car's weights serve every car, else (out, in, B); b (out, 1) or (out, B)."""
    out, start = [], 0
    shared = weights.shape[-1] == 1
    for (n_out, n_in), _ in layer_shapes(n_inputs, hidden):
        w = weights[start:start + n_out * n_in].reshape(n_out, n_in, weights.shape[-1])
        start += n_out * n_in
        b = weights[start:start + n_out]
        start += n_out
        out.append(Dense(w[..., 0] if shared else w, b))
    return tuple(out)


class Policy(Controller):
    """``U = u_max tanh(MLP(features))``: a stateless learned feedback (module docstring)."""

    model: VehicleParams = param(doc="the controller's car: its geometry and the features' scales")
    weights: jax.Array = param(shape=(None,), doc="the network's weights and biases, layer by layer, flat")
    hidden: tuple = static(doc="the hidden layers' widths")
    u_max: jax.Array = param(3000.0, shape=(), doc="actuator force limit [N]")
    network: tuple | None = param(None, doc="the layers (Dense), read from weights by prepare()")

    name = "policy"

    @property
    def n_inputs(self) -> int:
        """The network's input width: the features per car (:meth:`features`)."""
        return N_FEATURES

    def features(self, obs: Observation) -> jax.Array:
        """The network's input: the state in per-corner deviations, scaled to O(1) (module docstring).

        The one place the observation enters the network: an input added later (a preview window of
        the coming road) is appended here, and :attr:`n_inputs` counts it.

        Args:
          obs: the observation (batch-last).

        Returns:
          The features, shape (:attr:`n_inputs`, B): suspension deflections, tyre deflections, body
          corner velocities, wheel velocities, four each, dimensionless.
        """
        mats = car_matrices(self.model)
        x = obs.x
        s_defl, s_tyre, s_body, s_wheel = feature_scales(self.model)
        return jnp.concatenate([(corner_heights(self.model, x.body, mats) - x.wheel) / s_defl,
                                (x.wheel - obs.q) / s_tyre,
                                corner_heights(self.model, x.body_rate, mats) / s_body,
                                x.wheel_rate / s_wheel], axis=0)

    def prepare(self) -> "Policy":
        """Read the layers from the flat weights once per rollout (not at every control period).

        Returns:
          The policy with :attr:`network` filled in.
        """
        return self.replace(network=_unravel(self.weights, self.n_inputs, self.hidden))

    def update(self, state, obs: Observation):
        """The network's forces for the observation; no state.

        Args:
          state: unused (``()``).
          obs: the observation (batch-last).

        Returns:
          ``(u, state)``: the forces U_i [N], shape (4, B), within ``(-u_max, u_max)``.
        """
        h = self.features(obs)
        layers = self.network if self.network is not None else _unravel(self.weights, self.n_inputs, self.hidden)
        for i, layer in enumerate(layers):
            z = matvec(layer.W, h) + layer.b
            h = jnp.tanh(z) if i < len(layers) - 1 else z
        return self.u_max * jnp.tanh(h), state

    def layers(self) -> list:
        """The network's (W, b) pairs, read from the flat weights (batch axes leading, as the fields').

        Returns:
          ``[(W, b), ...]``: W of shape (..., width, inputs), b of shape (..., width), the output layer last.
        """
        w = jnp.asarray(self.weights)
        out, start = [], 0
        for (n_out, n_in), _ in layer_shapes(self.n_inputs, self.hidden):
            out.append((w[..., start:start + n_out * n_in].reshape(w.shape[:-1] + (n_out, n_in)),
                        w[..., start + n_out * n_in:start + n_out * (n_in + 1)]))
            start += n_out * (n_in + 1)
        return out

    def validate(self):
        """Check the layout and the concrete values; returns ``self`` (see :meth:`Controller.validate`).

        Raises:
          TypeError: ``hidden`` not a tuple of integers.
          ValueError: a width below 1, a weight vector of another length than :func:`weight_count`,
            non-finite weights, or ``u_max`` not finite and > 0; each naming the field.
        """
        _check_hidden(self.hidden)
        n = weight_count(self.n_inputs, self.hidden)
        size = int(np.shape(self.weights)[-1]) if np.ndim(self.weights) else 0
        if size != n:
            raise ValueError(f"policy.weights has {size} entries per car, where {self.n_inputs} inputs and "
                             f"hidden = {self.hidden} take {n}; allowed: a vector of init_weights' layout "
                             f"(jaxsusp.controllers.policy builds one)")
        if not isinstance(self.weights, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(self.weights))):
            raise ValueError("policy.weights holds non-finite values; allowed: finite weights")
        check_positive("policy", "u_max", self.u_max)
        self.model.validate()
        return self


class PreviewPolicy(Policy):
    """A :class:`Policy` that also reads the coming road: its input is the state features and, after
    them, the previewed road at :attr:`taps` (module docstring, "Preview")."""

    preview: Preview = static(None, doc="the road preview it reads")
    taps: tuple = static(((), (), (), ()), doc="control periods ahead of each wheel's preview inputs (FL, FR, "
                                               "RL, RR)")
    dt: float = static(1e-3, doc="the control period the taps count [s]")

    @property
    def n_inputs(self) -> int:
        """The network's input width: the 16 state features and one input per tap."""
        return N_FEATURES + sum(len(t) for t in self.taps)

    def features(self, obs: Observation) -> jax.Array:
        """The state features of :meth:`Policy.features`, then the previewed road relative to the road now.

        Args:
          obs: the observation (batch-last), its ``preview`` (H, 4, B).

        Returns:
          The features, shape (:attr:`n_inputs`, B): the 16 of the state, then per wheel (FL, FR, RL,
          RR) ``(q_i[k + j] - q_i[k]) / (F_s / k_t)`` for each ``j`` of :attr:`taps`, dimensionless.
        """
        rows = np.asarray([j - 1 for t in self.taps for j in t], np.int32)
        wheels = np.asarray([i for i, t in enumerate(self.taps) for _ in t], np.int32)
        q = jnp.broadcast_to(obs.q, obs.x.wheel.shape)
        scale = jnp.broadcast_to(feature_scales(self.model)[0], q.shape)
        ahead = (obs.preview[rows, wheels] - q[wheels]) / scale[wheels]
        return jnp.concatenate([super().features(obs), ahead], axis=0)

    def update(self, state, obs: Observation):
        """:meth:`Policy.update`, at the control period the taps are counted in.

        Raises:
          ValueError: the control period is not :attr:`dt`.
        """
        if abs(float(obs.dt) - self.dt) > 1e-9 * self.dt:
            raise ValueError(f"policy.dt = {self.dt:g} s, but the control period is {float(obs.dt):g} s; allowed: "
                             f"the control period the preview's taps count (policy(dt=...))")
        return super().update(state, obs)

    def validate(self):
        """:meth:`Policy.validate`, and taps within the preview; returns ``self``.

        Raises:
          ValueError: as :meth:`Policy.validate`; no preview, or a tap beyond its samples, naming
            ``policy.taps``; ``dt`` not > 0.
        """
        check_positive("policy", "dt", self.dt)
        if not isinstance(self.preview, Preview):
            raise ValueError(f"policy.preview = {self.preview!r}; allowed: a jaxsusp.controllers.Preview "
                             f"(jaxsusp.controllers.policy(lookahead=...) builds one)")
        if len(self.taps) != 4 or not all(isinstance(j, int) and 1 <= j <= self.preview.samples
                                          for t in self.taps for j in t):
            raise ValueError(f"policy.taps = {self.taps!r}; allowed: four tuples of periods ahead in 1 .. "
                             f"{self.preview.samples} (the preview's samples)")
        return super().validate()


def preview_taps(model: VehicleParams, speed: float, dt: float, lookahead: float, wheelbase: bool,
                 spacing: float = PREVIEW_SPACING) -> tuple:
    """The periods ahead of each wheel's preview inputs (module docstring, "Preview").

    Args:
      model: the car (concrete ``a`` and ``b``).
      speed: the design speed [m/s].
      dt: the control period [s].
      lookahead: the sensor's distance ahead of the front wheels [m].
      wheelbase: preview the rear wheels from the front tracks.
      spacing: road between two inputs [m].

    Returns:
      Four tuples (FL, FR, RL, RR) of ``j = s, 2 s, ..`` up to the wheel's horizon, ``s =
      max(1, round(spacing / (speed dt)))``.
    """
    horizons, _ = preview_horizons(model, speed, dt, lookahead, wheelbase)
    stride = max(1, int(math.floor(float(spacing) / (float(speed) * float(dt)) + 0.5)))
    return tuple(tuple(range(stride, n + 1, stride)) for n in horizons)


def _check_hidden(hidden) -> tuple:
    """``hidden`` as a tuple of widths >= 1, or the error naming ``policy.hidden``."""
    if not isinstance(hidden, tuple) or not all(isinstance(h, (int, np.integer)) and not isinstance(h, bool)
                                                for h in hidden):
        raise TypeError(f"policy.hidden = {hidden!r} must be a tuple of integers (the hidden layers' widths), "
                        f"e.g. (32, 32)")
    if not hidden or min(hidden) < 1:
        raise ValueError(f"policy.hidden = {hidden!r}; allowed: one or more widths >= 1")
    return hidden


def policy(params: VehicleParams | None = None, *, key=0, hidden=(32, 32), u_max=3000.0,
           output_scale=0.01, lookahead=0.0, wheelbase=False, noise=0.0, speed=20.0, dt=1e-3,
           preview_spacing=PREVIEW_SPACING) -> Policy:
    """An untrained policy for ``params`` (default the article's car), close to passive.

    With a ``lookahead`` or ``wheelbase`` it is a :class:`PreviewPolicy`: it declares the
    :class:`~jaxsusp.controllers.Preview` that :func:`~jaxsusp.controllers.preview_lqr` of the same
    options declares, and reads it every ``preview_spacing`` metres (module docstring, "Preview");
    without either it is the plain :class:`Policy` (``speed``, ``dt`` and ``preview_spacing``
    unused).

    Args:
      params: the car the features are measured with (default :meth:`VehicleParams.paper`).
      key: a JAX PRNG key, or an integer seed of one, for :func:`init_weights` (the same key gives
        the same weights).
      hidden: the hidden layers' widths (a tuple or list of integers >= 1).
      u_max: actuator force limit [N], > 0: the forces saturate smoothly at it.
      output_scale: the output layer's initial weights relative to LeCun's, > 0.
      lookahead: the look-ahead sensor's distance ahead of the front wheels [m] (0: none).
      wheelbase: preview the rear wheels from the front tracks (the delayed layout's roads).
      noise: the preview's measurement noise [m] (the engine adds it).
      speed: the speed the taps are placed for [m/s] (the roads' speed).
      dt: the control period the taps count [s] (the run's ``control_dt``, default its ``dt``).
      preview_spacing: road between two preview inputs of a wheel [m], > 0.

    Returns:
      The controller: a :class:`Policy`, or a :class:`PreviewPolicy` with a preview.

    Raises:
      TypeError: ``params`` not a ``VehicleParams``, ``hidden`` not integers, ``key`` neither a key
        nor an integer, a non-real ``u_max``, ``output_scale`` or preview number, or ``wheelbase``
        not a bool.
      ValueError: a width below 1, ``u_max`` or ``output_scale`` not finite and > 0, a preview
        number out of range (or traced), noise without a preview, wheelbase preview on a car whose
        rear wheels are less than a period behind, or a preview shorter than one spacing; each named.
    """
    params = VehicleParams.paper() if params is None else check_model("policy", params, "params")
    hidden = _check_hidden(tuple(hidden) if isinstance(hidden, list) else hidden)
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        if key < 0:
            raise ValueError(f"policy.key = {key}; allowed: a PRNG key or an integer seed >= 0")
        key = jax.random.PRNGKey(int(key))
    elif not (isinstance(key, jax.Array) and (jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
                                               or (key.dtype == jnp.uint32 and key.shape == (2,)))):
        raise TypeError(f"policy.key = {key!r:.60} must be a JAX PRNG key or an integer seed >= 0")
    f = jnp.result_type(float)
    scale = real_array("policy", "output_scale", output_scale, f)
    check_positive("policy", "output_scale", scale)
    wheelbase = check_flag("policy", "wheelbase", wheelbase)
    check_preview_numbers("policy", lookahead=lookahead, noise=noise, dt=dt, speed=speed,
                          preview_spacing=preview_spacing)
    hidden = tuple(int(h) for h in hidden)
    u_max = real_array("policy", "u_max", u_max, f)
    if not wheelbase and float(lookahead) == 0.0:
        if float(noise):
            raise ValueError(f"policy.noise = {noise!r}, but there is no preview (lookahead 0, wheelbase False); "
                             f"allowed: 0")
        return Policy(model=params, weights=init_weights(key, N_FEATURES, hidden, scale, f), hidden=hidden,
                      u_max=u_max)
    taps = preview_taps(params, float(speed), float(dt), float(lookahead), wheelbase, float(preview_spacing))
    _, delay = preview_horizons(params, float(speed), float(dt), float(lookahead), wheelbase)
    if wheelbase and delay < 1:
        raise ValueError(f"policy.wheelbase = True, but the rear wheels are {delay} whole periods behind the front "
                         f"ones at speed {float(speed):g} m/s and dt {float(dt):g} s; allowed: a delay "
                         f"(a + b) / (speed dt) of at least one period, or wheelbase=False")
    n_taps = sum(len(t) for t in taps)
    if not n_taps:
        raise ValueError(f"policy.lookahead = {float(lookahead):g} m is shorter than policy.preview_spacing = "
                         f"{float(preview_spacing):g} m: no preview input; allowed: a lookahead of at least the "
                         f"spacing, or a smaller preview_spacing")
    preview = Preview(samples=max(j for t in taps for j in t), wheelbase=wheelbase, lookahead=float(lookahead),
                      noise=float(noise))
    return PreviewPolicy(model=params, weights=init_weights(key, N_FEATURES + n_taps, hidden, scale, f),
                         hidden=hidden, u_max=u_max, preview=preview, taps=taps, dt=float(dt))
