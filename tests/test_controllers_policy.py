"""The learned policy (jaxsusp.controllers.policy): its forces within u_max and smooth, batches of weights,
its gradient through a rollout against finite differences, the XLA engine, make, the tuning family (its
identity transform, a recipe, a few real steps and an exact resume) and the tuned result read back."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import tune
from jaxsusp._tree import event_ndims, to_batch_last
from jaxsusp.config import ConfigError
from jaxsusp.controllers import Observation, make
from jaxsusp.controllers.policy import (N_FEATURES, Policy, PreviewPolicy, feature_scales, init_weights, layer_shapes,
                                         weight_count)
from jaxsusp.model import CarState
from errors import raises_naming
from tuning_helpers import ROOT, fake, write_recipe

CAR = js.VehicleParams.paper()
DT = 1e-3


def _observations(n, seed=0, scale=1.0):
    """``n`` random observations of the car about its passive RMS, times ``scale`` (batch-last, B = n)."""
    rng = np.random.default_rng(seed)
    draw = lambda rows, rms: jnp.asarray(scale * rms * rng.standard_normal((rows, n)))  # noqa: E731
    return Observation(jnp.zeros(()), CarState(draw(3, 0.02), draw(4, 0.02), draw(3, 0.1), draw(4, 0.3)),
                       draw(4, 0.02), DT)


@jax.jit
def _forces(pol, obs):
    """The policy's forces for batch-last observations, as the engine calls it (its batch axes leading)."""
    ready = to_batch_last(pol, event_ndims(pol), jnp.shape(pol.weights)[:-1]).prepare()
    return ready.update((), obs)[0]


def _features(pol, obs):
    """The policy's features of batch-last observations, its leaves batch-last as the engine hands them."""
    return to_batch_last(pol, event_ndims(pol), ()).features(obs)


def test_forces_stay_within_u_max_and_move_smoothly_with_the_state():
    pol = js.controllers.policy(CAR, key=3, hidden=(8,), u_max=2000.0, output_scale=50.0)   # it saturates
    u = _forces(pol, _observations(3, scale=20.0))
    assert u.shape == (4, 3) and bool(jnp.all(jnp.abs(u) <= 2000.0)) and float(jnp.max(jnp.abs(u))) > 1900.0
    obs = _observations(3, seed=1)
    along = jax.jit(lambda s: _forces(pol, obs._replace(x=jax.tree_util.tree_map(lambda a: a + s * 1e-3, obs.x))))
    slope = [(along(h) - along(-h)) / (2 * h) for h in (1e-3, 5e-4)]   # a kink would make them disagree
    np.testing.assert_allclose(slope[0], slope[1], rtol=1e-4, atol=1e-6)
    assert float(jnp.max(jnp.abs(slope[1]))) > 1.0


def test_a_batch_of_weights_is_a_batch_of_policies_and_vmaps():
    pol = js.controllers.policy(CAR, key=3, hidden=(8,))
    stack = jnp.stack([init_weights(jax.random.PRNGKey(i), N_FEATURES, (8,), 1.0) for i in range(3)])
    obs = _observations(3, seed=1)
    batched = _forces(pol.replace(weights=stack), obs)            # a leading axis: three policies, a car each
    mapped = jax.vmap(lambda w: _forces(pol.replace(weights=w), obs))(stack)       # (3, 4, 3): each on every car
    for i in range(3):
        np.testing.assert_allclose(batched[:, i], mapped[i, :, i], rtol=1e-12)
    assert not np.allclose(mapped[0], mapped[1])


def test_the_untrained_policy_is_close_to_passive_and_its_key_fixes_it():
    a, b = js.controllers.policy(CAR, key=7), js.controllers.policy(CAR, key=jax.random.PRNGKey(7))
    np.testing.assert_array_equal(a.weights, b.weights)
    assert not np.array_equal(a.weights, js.controllers.policy(CAR, key=8).weights)
    assert a.weights.shape == (weight_count(N_FEATURES, (32, 32)),)
    assert float(jnp.max(jnp.abs(_forces(a, _observations(3))))) < 100.0     # tens of newtons
    (w1, b1), (w2, b2), (w3, b3) = a.layers()
    assert [w.shape for w in (w1, w2, w3)] == [s for s, _ in layer_shapes(N_FEATURES, (32, 32))]
    assert float(jnp.std(w3)) < 0.05 * float(jnp.std(w1)) and not jnp.any(b1) and not jnp.any(b3)


@pytest.mark.slow
def test_its_rollout_runs_on_xla_and_its_gradient_matches_finite_differences():
    pol = js.controllers.policy(CAR, key=1, hidden=(8,), output_scale=1.0)
    q = js.road.iso8608(jax.random.PRNGKey(0), "C", speed=20.0, duration=0.3, dt=DT)

    def loss(weights):     # not jitted: the finite differences rerun the rollout program of m below
        m = js.simulate_metrics(CAR, pol.replace(weights=weights), q, DT, bands=(), weighted=False)
        return m["heave_acc_rms"] + m["tyre_load_ratio"]

    m = js.simulate_metrics(CAR, pol, q, DT, bands=(), weighted=False)
    assert m["engine"] == "xla"
    with raises_naming(ValueError, "Policy"):
        js.simulate_metrics(CAR, pol, q, DT, bands=(), weighted=False, engine="native")
    g = jax.jit(jax.grad(loss))(pol.weights)
    direction = jax.random.normal(jax.random.PRNGKey(2), pol.weights.shape)
    h = 1e-6          # the damper's regularised square root curves sharply near rest: a small step
    fd = (loss(pol.weights + h * direction) - loss(pol.weights - h * direction)) / (2 * h)
    np.testing.assert_allclose(float(g @ direction), float(fd), rtol=1e-4)
    i = int(jnp.argmax(jnp.abs(g)))                                  # the single weight it is most sensitive to
    e = jnp.zeros_like(pol.weights).at[i].set(h)
    np.testing.assert_allclose(float(g[i]), float((loss(pol.weights + e) - loss(pol.weights - e)) / (2 * h)),
                               rtol=1e-4)


def test_make_builds_it_for_the_car_and_names_a_bad_option():
    car = CAR.replace(m=jnp.asarray(1700.0))
    pol = make("policy", car, hidden=[16], key=2, u_max=2500.0)
    assert isinstance(pol, Policy) and pol.hidden == (16,) and pol.model is car and float(pol.u_max) == 2500.0
    assert pol.weights.shape == (weight_count(N_FEATURES, (16,)),) and pol.validate() is pol
    with raises_naming(ValueError, "width"):
        make("policy", car, widths=[16])
    with raises_naming(ValueError, "policy.hidden"):
        make("policy", car, hidden=[0])
    with raises_naming(TypeError, "policy.hidden"):
        make("policy", car, hidden=[16.5])
    with raises_naming(ValueError, "policy.output_scale"):
        make("policy", car, output_scale=0.0)
    with raises_naming(ValueError, "policy.u_max"):
        pol.replace(u_max=jnp.asarray(-1.0)).validate()
    with raises_naming(ValueError, "policy.weights"):
        pol.replace(weights=pol.weights[:-1]).validate()
    with raises_naming(ValueError, "policy.weights"):
        pol.replace(weights=pol.weights.at[0].set(jnp.nan)).validate()


def test_the_family_tunes_the_weights_as_they_are_and_a_tuned_run_reads_back(tmp_path):
    assert tune.TUNABLE["policy"] == ("weights",) and "policy" in tune.FAMILIES
    pol = js.controllers.policy(CAR, hidden=(4,))
    problem = fake("policy", ("weights",), controller=pol)
    tune.check_start(problem.names, CAR, pol)                       # weights of any sign may start anywhere
    raw = {"weights": jnp.linspace(-1.0, 1.0, pol.weights.size)}
    _, tuned = tune.apply(problem, raw)
    np.testing.assert_allclose(tuned.weights, pol.weights + raw["weights"], rtol=0, atol=1e-15)   # p = p0 + r
    saved = dict(start_configuration=tune.start_configuration(problem),
                 raw={"weights": np.asarray(raw["weights"]).tolist()})
    (tmp_path / "tuned_parameters.json").write_text(json.dumps(saved))
    car, again = tune.load_tuned(tmp_path)
    assert isinstance(again, Policy) and again.hidden == (4,)
    np.testing.assert_allclose(again.weights, tuned.weights, rtol=0, atol=1e-15)


def test_the_shipped_recipe_loads_and_a_bad_width_names_its_line(tmp_path):
    recipe = tune.load_recipe(os.path.join(ROOT, "tuning", "policy.toml"))
    assert recipe["tune"]["kind"] == "policy" and recipe["tune"]["parameters"] == ["weights"]
    car, pol = tune.controller_from_recipe(recipe)
    assert isinstance(pol, Policy) and pol.hidden == tuple(recipe["controller"]["hidden"])
    text = ("[tune]\nkind = 'policy'\nparameters = ['weights']\n[controller]\nhidden = [8, 0]\n"
            "[roads]\nduration = 1.0\nwarmup = 0.2\nbatch = 2\nvalidation = 2\n")
    with raises_naming(ConfigError, "r.toml:5", "controller.hidden"):
        tune.load_recipe(write_recipe(tmp_path, text))


@pytest.mark.slow
def test_a_few_real_steps_lower_the_loss_and_resume_exactly(tmp_path):
    problem = tune.make_problem("policy", None, controller=js.controllers.policy(CAR, hidden=(8,)), duration=0.5,
                                warmup=0.1, batch=2, n_val=2, checkpoint_every=100, fixed_roads=True)
    whole = tune.tune(problem, 3, str(tmp_path / "whole"), learning_rate=1e-2, mode="reverse", progress=False)
    assert whole["engine"] == "xla" and whole["mode"] == "reverse"
    train = [h["train"] for h in whole["history"]]                 # the same roads every step: a descent
    assert train[-1] < train[0] and whole["after"]["loss"] < whole["before"]["loss"]
    moved = np.asarray(whole["raw"]["weights"])
    assert np.all(np.isfinite(moved)) and np.max(np.abs(moved)) > 1e-3
    tune.tune(problem, 2, str(tmp_path / "parts"), learning_rate=1e-2, mode="reverse", progress=False)
    resumed = tune.tune(problem, 3, str(tmp_path / "parts"), learning_rate=1e-2, mode="reverse", progress=False)
    np.testing.assert_array_equal(np.asarray(resumed["raw"]["weights"]), moved)
    assert [h["train"] for h in resumed["history"]] == train


# ---- the previewing policy

#: a 1 m sensor at 20 m/s and 1 ms: one input every 13 periods (0.26 m), 3 per front wheel and, with the
#: article's car's 155 periods of rear delay, 15 per rear wheel
PREVIEWING = dict(lookahead=1.0, wheelbase=True, hidden=(8,))


def test_its_preview_inputs_are_the_coming_road_relative_to_the_road_now():
    pol = js.controllers.policy(CAR, **PREVIEWING)
    assert isinstance(pol, PreviewPolicy) and pol.validate() is pol
    assert pol.taps == ((13, 26, 39),) * 2 + (tuple(range(13, 206, 13)),) * 2
    assert pol.preview.samples == 195 and pol.preview.wheelbase and pol.preview.lookahead == 1.0
    assert pol.n_inputs == N_FEATURES + 6 + 30 and pol.weights.shape == (weight_count(pol.n_inputs, (8,)),)
    obs = _observations(2)
    j, i = np.meshgrid(np.arange(1, 196), np.arange(4), indexing="ij")
    road = jnp.asarray(1e-3 * (j * 10 + i)[..., None] * np.array([1.0, -2.0]))     # (H, 4, 2): which j, which wheel
    got = np.asarray(_features(pol, obs._replace(preview=road)))
    np.testing.assert_array_equal(got[:N_FEATURES], np.asarray(_features(js.controllers.policy(CAR), obs)))
    scale = np.asarray(feature_scales(CAR)[0])
    want = [(np.asarray(road)[t - 1, w] - np.asarray(obs.q)[w]) / scale[w] for w in range(4) for t in pol.taps[w]]
    np.testing.assert_allclose(got[N_FEATURES:], np.stack(want), rtol=1e-12)
    # the road's absolute height does not move the inputs
    lifted = _features(pol, obs._replace(preview=road + 0.5, q=obs.q + 0.5,
                                       x=obs.x._replace(body=obs.x.body.at[0].add(0.5), wheel=obs.x.wheel + 0.5)))
    np.testing.assert_allclose(np.asarray(lifted), got, rtol=1e-9, atol=1e-9)


class _Snapshot(PreviewPolicy):
    """No force; its state keeps the features of the 201st control period (the rear wheels on the rough road)."""

    def init(self, obs):
        return jnp.zeros(()), jnp.zeros((self.n_inputs, obs.x.wheel.shape[-1]))

    def update(self, state, obs):
        i, kept = state
        return jnp.zeros_like(obs.x.wheel), (i + 1, jnp.where(i == 200, self.features(obs), kept))


@pytest.mark.slow
def test_in_a_rollout_its_preview_inputs_are_the_road_the_wheels_meet_later():
    pol = js.controllers.policy(CAR, **PREVIEWING)
    spy = _Snapshot(**{f: getattr(pol, f) for f in ("model", "weights", "hidden", "u_max", "preview", "taps", "dt")})
    q = np.asarray(js.road.iso8608(jax.random.PRNGKey(4), "C", speed=20.0, duration=0.4, dt=DT))     # (401, 4)
    traj = js.simulate(CAR, spy, jnp.asarray(q), DT, speed=20.0)
    kept = np.asarray(traj.controller_state[1]).reshape(-1)                     # one car: (n_inputs,)
    scale = np.asarray(feature_scales(CAR)[0])
    want = [(q[200 + t, w] - q[200, w]) / scale[w] for w in range(4) for t in pol.taps[w]]
    np.testing.assert_allclose(kept[N_FEATURES:], want, rtol=1e-9, atol=1e-12)
    assert np.all(kept[N_FEATURES:] != 0)                                      # the rear wheels' preview too


@pytest.mark.slow
def test_a_previewing_policy_runs_on_xla_and_its_gradient_matches_finite_differences():
    pol = js.controllers.policy(CAR, key=1, output_scale=1.0, **PREVIEWING)
    q = js.road.iso8608(jax.random.PRNGKey(0), "C", speed=20.0, duration=0.3, dt=DT)
    run = lambda w: js.simulate_metrics(CAR, pol.replace(weights=w), q, DT, bands=(), weighted=False,  # noqa: E731
                                        speed=20.0)
    def loss(w):
        m = run(w)
        return m["heave_acc_rms"] + m["tyre_load_ratio"]

    assert run(pol.weights)["engine"] == "xla"
    with raises_naming(ValueError, "preview"):
        js.simulate_metrics(CAR, pol, q, DT, bands=(), weighted=False, speed=20.0, engine="native")
    g = jax.jit(jax.grad(loss))(pol.weights)
    h = 1e-6
    direction = jax.random.normal(jax.random.PRNGKey(2), pol.weights.shape)
    # not jitted: the differences rerun the rollout program compiled above
    fd = (loss(pol.weights + h * direction) - loss(pol.weights - h * direction)) / (2 * h)
    np.testing.assert_allclose(float(g @ direction), float(fd), rtol=1e-4)
    # the weights that read the rear wheels' preview (first layer, the last inputs) reach the loss
    W1 = jnp.asarray(g)[:8 * pol.n_inputs].reshape(8, pol.n_inputs)
    assert float(jnp.max(jnp.abs(W1[:, -30:]))) > 0


def test_make_builds_a_previewing_policy_and_names_what_it_refuses():
    pol = make("policy", CAR, lookahead=5.0, wheelbase=True)
    assert isinstance(pol, PreviewPolicy) and [len(t) for t in pol.taps] == [19, 19, 31, 31]
    assert make("policy", CAR, lookahead=5.0).taps[2:] == ((), ())          # no rear preview without wheelbase
    assert [len(t) for t in make("policy", CAR, lookahead=5.0, preview_spacing=0.5).taps] == [10, 10, 0, 0]
    assert type(make("policy", CAR, speed=10.0)) is Policy                      # no preview: the plain policy
    for bad, name in ((dict(noise=0.01), "noise"), (dict(lookahead=-1.0), "lookahead"),
                      (dict(lookahead=0.1), "preview_spacing"), (dict(lookahead=5.0, preview_spacing=0.0),
                                                                  "preview_spacing"),
                      (dict(lookahead=5.0, dt=0.0), "dt"), (dict(lookahead=5.0, speed=float("nan")), "speed")):
        with raises_naming(ValueError, name):
            make("policy", CAR, **bad)
    with raises_naming(TypeError, "wheelbase"):
        make("policy", CAR, wheelbase="yes")
    with raises_naming(ValueError, "policy.weights"):
        pol.replace(weights=js.controllers.policy(CAR).weights).validate()
    with raises_naming(ValueError, "policy.taps"):
        pol.replace(taps=((500,), (), (), ())).validate()
    with raises_naming(ValueError, "policy.dt"):
        to_batch_last(pol, event_ndims(pol), ()).update((), _observations(1)._replace(
            preview=jnp.zeros((pol.preview.samples, 4, 1)), dt=2 * DT))


def test_a_recipe_builds_a_previewing_policy_and_a_tuned_one_reads_back(tmp_path):
    text = ("[tune]\nkind = 'policy'\nparameters = ['weights']\n[controller]\nhidden = [4]\nlookahead = 2.0\n"
            "wheelbase = true\n[roads]\nduration = 1.0\nwarmup = 0.2\nbatch = 2\nvalidation = 2\n")
    car, pol = tune.controller_from_recipe(tune.load_recipe(write_recipe(tmp_path, text)))
    assert isinstance(pol, PreviewPolicy) and pol.preview.lookahead == 2.0 and pol.preview.wheelbase
    problem = fake("policy", ("weights",), controller=pol)
    raw = {"weights": jnp.linspace(-1.0, 1.0, pol.weights.size)}
    _, tuned = tune.apply(problem, raw)
    saved = dict(start_configuration=tune.start_configuration(problem),
                 raw={"weights": np.asarray(raw["weights"]).tolist()})
    (tmp_path / "tuned_parameters.json").write_text(json.dumps(saved))
    _, again = tune.load_tuned(tmp_path)
    assert isinstance(again, PreviewPolicy) and again.taps == pol.taps and again.preview == pol.preview
    hash(again.taps)                                                            # static: hashable
    np.testing.assert_allclose(again.weights, tuned.weights, rtol=0, atol=1e-15)
    with raises_naming(ConfigError, "controller.preview_spacing"):
        tune.load_recipe(write_recipe(tmp_path, text.replace("wheelbase = true", "preview_spacing = -1.0")))
