"""The controller contract (jaxsusp.controllers.base): a user's controller, written outside the package
from the public names alone, and every built-in controller meet the same rules: subclassing makes an
immutable pytree, every array field declares its own shape, a contradicting shape or a non-controller
is refused before anything compiles, and the engine batches, differentiates and runs it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp.controllers import Controller, Observation, check_controller, param, static
from jaxsusp.model import CarState

CAR = js.VehicleParams.paper()
DT = 1e-3
#: the statistics without the ISO filters and bands, which these tests do not read (half the compile)
PLAIN = dict(weighted=False, bands=())


class HybridHook(Controller):
    """Skyhook on the body corners plus groundhook on the wheels, per corner:
    ``U_i = -c_sky_i dz_i + c_gnd_i dzu_i`` (the wheel feels -U_i), saturated at ``u_max`` (a user's controller)."""

    c_sky: jax.Array = param(shape=(4,), doc="skyhook damping per corner [N s/m]")
    c_gnd: jax.Array = param(jnp.zeros(4), doc="groundhook damping per corner [N s/m]")
    u_max: jax.Array | None = param(None, shape=(), doc="force limit [N]")
    clip: str = static("hard", doc="'hard' (clip) or 'none'")
    name = "hybrid-hook"

    def update(self, state, obs):
        dz = js.model.corner_heights(CAR, obs.x.body_rate)          # absolute corner velocities (4, B)
        u = -self.c_sky * dz + self.c_gnd * obs.x.wheel_rate
        if self.u_max is not None and self.clip == "hard":
            u = jnp.clip(u, -self.u_max, self.u_max)
        return u, state


class SkyhookTimesTwo(js.controllers.Skyhook):
    """A subclass of a built-in, not decorated: twice the skyhook force."""

    def update(self, state, obs):
        u, state = super().update(state, obs)
        return 2.0 * u, state


def _q(n_roads=2, n=301):
    t = np.arange(n) * DT
    left = 0.01 * np.sin(2 * np.pi * 2.0 * t)[:, None] * np.ones((1, 2))
    right = 0.006 * np.sin(2 * np.pi * 3.0 * t + 1.0)[:, None] * np.ones((1, 2))
    one = np.stack([left[:, 0], right[:, 0], left[:, 1], right[:, 1]], axis=1)
    return jnp.asarray(np.stack([one * (1 + 0.5 * r) for r in range(n_roads)]))


BUILT_INS = {
    "passive": lambda: js.controllers.passive(),
    "skyhook": lambda: js.controllers.skyhook(3000.0, u_max=2000.0),
    "lqr": lambda: js.controllers.lqr(CAR),
    "psmc": lambda: js.controllers.psmc(CAR),
    "policy": lambda: js.controllers.policy(CAR, hidden=(8,)),
    "designed": lambda: js.controllers.designed(js.controllers.lqr(CAR)),
    "hybrid": lambda: HybridHook(c_sky=jnp.array([2e3, 2e3, 3e3, 3e3]), u_max=jnp.asarray(2500.0)),
    "subclass": lambda: SkyhookTimesTwo(c_sky=jnp.asarray(1500.0), model=CAR),
}


def _array_fields(c, prefix=""):
    """(path, field, value) of every array field, nested controllers included (not the car model)."""
    out = []
    for f in dataclasses.fields(c):
        v = getattr(c, f.name)
        if f.metadata.get("static") or v is None:
            continue
        if isinstance(v, Controller):
            out += _array_fields(v, f"{prefix}{f.name}.")
        elif not dataclasses.is_dataclass(v):
            out.append((prefix + f.name, f, v))
    return out


@pytest.mark.parametrize("kind", [pytest.param(k, marks=pytest.mark.slow) if k in ("lqr", "designed") else k
                                  for k in BUILT_INS])
def test_every_controller_is_an_immutable_pytree_whose_arrays_declare_their_shapes(kind):
    c = BUILT_INS[kind]()
    assert dataclasses.is_dataclass(c) and isinstance(c, Controller)
    leaves, tree = jax.tree_util.tree_flatten(c)
    again = jax.tree_util.tree_unflatten(tree, leaves)
    assert type(again) is type(c) and all(np.array_equal(a, b) for a, b in zip(leaves, jax.tree_util.tree_leaves(again)))
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.name_of_a_field = 1.0
    assert check_controller(c) is c
    for path, f, v in _array_fields(c):
        declared = f.metadata.get("shape")
        assert declared is not None, path                          # every array field says its own shape
        assert np.ndim(v) >= len(declared), path
        if declared:                                               # a contradicting size is refused, by name
            wrong = jnp.zeros(tuple(3 if d is None else d + 1 for d in declared))
            bad = _replace_path(c, path, wrong)
            with pytest.raises(ValueError, match=path.split(".")[-1]):
                check_controller(bad)
    # one control instant, one car and two cars: (4, B) forces from batch-last fields
    for B in (1, 2):
        obs = Observation(jnp.asarray(0.0), CarState(jnp.full((3, B), 0.01), jnp.zeros((4, B)),
                                                     jnp.full((3, B), 0.1), jnp.full((4, B), -0.2)),
                          jnp.zeros((4, B)), DT)
        u, _ = _one_period(c, obs)
        assert u.shape in ((4, B), (4, 1)) and np.all(np.isfinite(u)), kind


def _replace_path(c, path, value):
    head, _, rest = path.partition(".")
    return c.replace(**{head: _replace_path(getattr(c, head), rest, value) if rest else value})


def _one_period(c, obs):
    """``prepare``, ``init`` and ``update`` on batch-last fields of one car (what the engine runs)."""
    from jaxsusp.controllers.base import to_batch_last, event_ndims

    ready = jax.jit(lambda c: to_batch_last(c, event_ndims(c), ()).prepare())(c)
    return jax.jit(lambda c, o: c.update(c.init(o), o))(ready, obs)


@pytest.mark.slow
def test_a_per_corner_gain_of_shape_4_is_one_car_and_leading_axes_are_cars():
    q = _q(1, n=101)[0]
    one = HybridHook(c_sky=jnp.array([1e3, 2e3, 3e3, 4e3]))
    m1 = js.simulate_metrics(CAR, one, q, DT, **PLAIN)
    assert np.shape(m1["heave_acc_rms"]) == ()
    three = HybridHook(c_sky=jnp.array([1e3, 2e3, 3e3, 4e3]) * jnp.arange(1.0, 4.0)[:, None])
    m3 = js.simulate_metrics(CAR, three, q, DT, **PLAIN)
    assert np.shape(m3["heave_acc_rms"]) == (3,)
    np.testing.assert_allclose(m3["heave_acc_rms"][0], m1["heave_acc_rms"], rtol=1e-12)
    # vmap over the gains is the batch
    mv = jax.vmap(lambda g: js.simulate_metrics(CAR, HybridHook(c_sky=g), q, DT, **PLAIN)["heave_acc_rms"])(three.c_sky)
    np.testing.assert_allclose(mv, m3["heave_acc_rms"], rtol=1e-12)


@pytest.mark.slow
def test_a_users_controller_rides_differentiates_and_its_gradient_matches_finite_differences():
    q = _q(2)
    ctrl = HybridHook(c_sky=jnp.full(4, 2500.0), c_gnd=jnp.full(4, 300.0), u_max=jnp.asarray(3000.0))
    traj = js.simulate(CAR, ctrl, q[0], DT)
    assert traj.u.shape == (q.shape[1], 4) and not bool(traj.diverged)
    passive = js.simulate_metrics(CAR, js.controllers.passive(), q, DT, **PLAIN)
    # (no force limit here and below: the finite differences reuse this program)
    m = js.simulate_metrics(CAR, HybridHook(c_sky=ctrl.c_sky, c_gnd=jnp.zeros(4)), q, DT, **PLAIN)
    # its effect, measured: the skyhook part calms the body against the passive car (-10 %)
    assert float(jnp.mean(m["heave_acc_rms"])) < 0.92 * float(jnp.mean(passive["heave_acc_rms"]))

    def loss(c_sky, c_gnd):                      # no force limit: a smooth loss for the differences
        c = HybridHook(c_sky=c_sky, c_gnd=c_gnd)
        r = js.simulate_metrics(CAR, c, q, DT, **PLAIN)
        return jnp.mean(r["heave_acc_rms"]) + 0.1 * jnp.mean(r["tyre_load_ratio"])

    g_sky, g_gnd = jax.grad(loss, argnums=(0, 1))(ctrl.c_sky, ctrl.c_gnd)
    f = loss                                     # not jitted: the rollout program of m above, compiled once
    for g, which in ((g_sky, 0), (g_gnd, 1)):
        d = jnp.array([1.0, -0.5, 0.25, 2.0])
        h = 0.02
        args = [ctrl.c_sky, ctrl.c_gnd]
        plus, minus = list(args), list(args)
        plus[which], minus[which] = args[which] + h * d, args[which] - h * d
        fd = (f(*plus) - f(*minus)) / (2 * h)
        np.testing.assert_allclose(float(jnp.dot(g, d)), float(fd), rtol=1e-4)   # as the engine's own checks


def test_a_subclass_of_a_built_in_runs_its_own_law_on_the_xla_engine():
    q = _q(1)[0]
    base = js.controllers.skyhook(1500.0, model=CAR)
    twice = SkyhookTimesTwo(c_sky=jnp.asarray(1500.0), model=CAR)
    a = js.simulate(CAR, base, q, DT)
    b = js.simulate(CAR, twice, q, DT)
    assert float(jnp.max(jnp.abs(b.u[1:]))) > 1.5 * float(jnp.max(jnp.abs(a.u[1:])))
    with pytest.raises(ValueError, match="SkyhookTimesTwo"):
        js.simulate_metrics(CAR, twice, q, DT, engine="native")


def test_what_is_not_a_controller_or_holds_the_wrong_thing_is_refused_before_compiling():
    class Plain:                                   # init/update, but not a Controller
        def init(self, obs):
            return ()

        def update(self, state, obs):
            return jnp.zeros_like(obs.q), state

    q = _q(1)[0]
    with pytest.raises(TypeError, match="Controller"):
        js.simulate_metrics(CAR, Plain(), q, DT)
    with pytest.raises(TypeError, match="HybridHook"):
        js.simulate_metrics(CAR, HybridHook, q, DT)
    with pytest.raises(TypeError, match="c_gnd"):
        js.simulate_metrics(CAR, HybridHook(c_sky=jnp.ones(4), c_gnd="soft"), q, DT)
    with pytest.raises(ValueError, match="c_sky"):
        js.simulate_metrics(CAR, HybridHook(c_sky=jnp.ones(3)), q, DT)

    class Undeclared(Controller):
        gain: jax.Array = param()                   # an array field that says no shape

        def update(self, state, obs):
            return -self.gain * obs.x.wheel_rate, state

    with pytest.raises(ValueError, match="gain"):
        js.simulate_metrics(CAR, Undeclared(jnp.ones(4)), q, DT)

    class WrongForce(HybridHook):
        def update(self, state, obs):
            return jnp.zeros((4, 4, 1)), state

    with pytest.raises(ValueError, match="WrongForce"):
        js.simulate_metrics(CAR, WrongForce(c_sky=jnp.ones(4)), q, DT)
    with pytest.raises(TypeError, match="shape"):
        param(shape=4)


def test_a_stateless_controller_writes_only_update_and_list_defaults_are_arrays():
    class Gains(Controller):
        k: jax.Array = param([1.0, 2.0, 3.0, 4.0])

        def update(self, state, obs):
            return -self.k * obs.x.wheel_rate, state

    a, b = Gains(), Gains()
    assert a.k.shape == (4,) and a.k is not b.k and dataclasses.fields(Gains)[0].metadata["shape"] == (4,)
    assert a.init(None) == () and a.prepare() is a and a.replace(k=2 * a.k).k[3] == 8.0


def _one_short_line(text):
    assert "\n" not in text and len(text) < 200, text
    assert "[" not in text and "array(" not in text.lower(), text       # no array dumps


def test_every_controller_prints_as_one_short_line_with_its_numbers_and_shapes():
    for name, make in BUILT_INS.items():
        c = make() if name != "designed" else js.controllers.Designed(BUILT_INS["psmc"]())   # not designed: no compile
        _one_short_line(repr(c))
        assert repr(c).startswith(type(c).__name__ + "("), name
    assert repr(js.controllers.passive()) == "Passive()"
    sky = repr(js.controllers.skyhook(3000.0, u_max=2000.0, ideal=True))
    assert "c_sky=3000 N s/m" in sky and "u_max=2000 N" in sky and "ideal=True" in sky
    psmc = repr(BUILT_INS["psmc"]())
    assert "T=0.02 s" in psmc and "(3, 2, 5)" in psmc and "centres" in psmc and "reference" not in psmc   # at default
    # a user's subclass gets the same for free: its (4,) gains by shape, its setting at its default left out
    hybrid = repr(BUILT_INS["hybrid"]())
    assert hybrid.startswith("HybridHook(") and "u_max=2500 N" in hybrid and "(4,)" in hybrid and "clip" not in hybrid
    assert repr(BUILT_INS["subclass"]()).startswith("SkyhookTimesTwo(c_sky=1500")
    # a batch: its scalars as ranges, its batch shape at the end
    batched = repr(js.controllers.skyhook(jnp.linspace(1000.0, 5000.0, 8)))
    _one_short_line(batched)
    assert "c_sky=1000..5000" in batched and batched.endswith("batch shape (8,))")
    traced = []
    jax.make_jaxpr(lambda c: traced.append(repr(c)) or c.c_sky)(js.controllers.skyhook(3000.0))
    assert "c_sky=traced" in traced[0]


def test_a_controller_with_its_own_repr_keeps_it_and_tables_show_every_field():
    class Named(HybridHook):
        def __repr__(self):
            return "mine"

    assert repr(Named(c_sky=jnp.ones(4))) == "mine"
    for c in (BUILT_INS["psmc"](), BUILT_INS["hybrid"]()):
        table = c._repr_html_()
        assert table.startswith("<table>") and table.count("<tr>") == 1 + len(dataclasses.fields(c))
        assert "[" not in table
    table = BUILT_INS["hybrid"]()._repr_html_()
    assert "<td><code>c_sky</code></td><td>shape (4,)</td><td>N s/m</td>" in table
