"""Bad input a user might give is refused with a message naming the parameter, before compiling.

Each case here was once accepted silently (a wrong result or NaN) or failed deep inside jax with a
message that did not name the parameter (found by probing the public API, 2026-12-17).
"""

import jax
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import controllers, metrics, road, tune
from errors import raises_naming

KEY = jax.random.PRNGKey(0)
CAR = js.VehicleParams.paper()


@pytest.mark.parametrize("call, error, names", [
    # 'False' is truthy: it used to select the ideal law
    (lambda: controllers.skyhook(3000.0, ideal="False"), TypeError, ("skyhook.ideal", "'False'")),
    (lambda: controllers.skyhook(3000.0, ideal=1), TypeError, ("skyhook.ideal", "1")),
    (lambda: controllers.skyhook(None), TypeError, ("skyhook.c_sky", "None")),
    (lambda: controllers.skyhook(3000 + 1j), TypeError, ("skyhook.c_sky", "3000+1j")),
    (lambda: controllers.skyhook(model="paper"), TypeError, ("skyhook", "model", "'paper'")),
    (lambda: controllers.lqr("paper"), TypeError, ("lqr", "params", "'paper'")),
    (lambda: controllers.lqr(tyre_defl=None), TypeError, ("lqr.tyre_defl", "None")),
    (lambda: controllers.lqr(model_actuator_tau="ideal"), ValueError, ("lqr.model_actuator_tau", "'ideal'")),
    (lambda: controllers.psmc(k1=[4 + 1j, 4, 4]), TypeError, ("psmc.k1", "4+1j")),
    (lambda: controllers.psmc(model="x"), TypeError, ("psmc", "model", "'x'")),
    (lambda: controllers.psmc(stats_after="late").validate(), ValueError, ("psmc.stats_after", "'late'")),
    (lambda: controllers.psmc(stats_after=-1.0).validate(), ValueError, ("psmc.stats_after", "-1.0")),
    (lambda: controllers.psmc(stats_after=float("nan")).validate(), ValueError, ("psmc.stats_after", "nan")),
])
def test_controller_factories_name_the_bad_argument(call, error, names):
    with raises_naming(error, *names):
        call()


def test_good_controller_arguments_still_pass():
    assert controllers.skyhook(3000.0, ideal=True).name == "skyhook-ideal"
    assert controllers.skyhook(np.float32(3000.0), ideal=np.bool_(False)).name == "skyhook"
    assert controllers.psmc(stats_after=2).validate().stats_after == 2
    assert controllers.lqr(model_actuator_tau=None).validate().name == "lqr"


@pytest.mark.parametrize("call, names", [
    (lambda: road.iso8608(KEY, "C", 20.0, 0.5, 1.0), ("duration", "0.5")),
    # rounding used to make this a 0.6 s road; the random roads take whole steps only, as the CLI
    (lambda: road.iso8608(KEY, "C", 20.0, 0.5, 0.3), ("duration", "0.5")),
    (lambda: road.iso8608(KEY, "C", 20.0, 1.0005, 1e-3), ("duration", "1.0005")),
    (lambda: road.bump(0.05, 2.0, 20.0, 0.504, 1e-2), ("duration", "0.504")),
    (lambda: road.time_grid(0.504, 1e-2), ("duration", "0.504")),
    (lambda: road.iso8608_stream(jax.random.split(KEY, 2), "C", 20.0, 0.504, 1e-2), ("duration", "0.504")),
    (lambda: road.from_profile(np.linspace(0, 20, 21), np.zeros(21) + 0.05j, 10.0, 0.2, 1e-3),
     ("height", "complex")),
    (lambda: road.from_profile(np.array(["a"] * 21), np.zeros(21), 10.0, 0.2, 1e-3),
     ("distance", "<U1")),
])
def test_roads_refuse_a_duration_they_would_round_and_complex_heights(call, names):
    with raises_naming(ValueError, *names):
        call()


def test_road_durations_of_whole_steps_still_pass():
    assert road.iso8608(KEY, "C", 20.0, 0.5, 1e-3).shape == (501, 4)
    assert road.bump(0.05, 2.0, 20.0, 0.3, 1e-3).shape == (301, 4)
    assert road.from_profile(np.linspace(0, 20, 21), np.zeros(21), 10.0, 0.2, 1e-3).shape == (201, 4)
    # distance / speed is seldom a whole number of steps: an event rounds where that changes it by <= 0.1 %
    assert road.bump(0.05, 2.0, 30.0, 20.0 / 30.0, 1e-3).shape == (668, 4)


@pytest.mark.parametrize("call, names", [
    (lambda: CAR.equivalent_linear(-0.1), ("v_rms", "-0.1")),
    (lambda: CAR.equivalent_linear(0.0), ("v_rms", "0.0")),
    (lambda: CAR.equivalent_linear(0.2, d_rms=float("nan")), ("d_rms", "nan")),
    (lambda: js.modal_frequencies(CAR.replace(m=-1.0)), ("VehicleParams.m", "-1")),
    (lambda: js.linearize(CAR.replace(m=-1.0)), ("VehicleParams.m", "-1")),
])
def test_car_functions_refuse_an_invalid_car(call, names):
    with raises_naming(ValueError, *names):
        call()


def test_simulate_checks_the_time_grid_before_compiling():
    q = np.zeros((201, 4))
    with raises_naming(ValueError, "control_dt", "0.003"):
        js.simulate(CAR, controllers.skyhook(3000.0), q, 1e-3, control_dt=3e-3)
    with raises_naming(ValueError, "control_dt", "0.003"):
        js.simulate_metrics(CAR, controllers.skyhook(3000.0), q, 1e-3, control_dt=3e-3)
    for fn in (js.simulate, js.simulate_metrics):
        with raises_naming(ValueError, "dt", "None"):
            fn(CAR, controllers.passive(), q, None)


def test_simulate_accepts_a_float32_control_period():
    """np.float32(2e-3) / 1e-3 = 2.0000001: still the whole multiple meant."""
    q = np.zeros((201, 4))
    a = js.simulate_metrics(CAR, controllers.skyhook(3000.0), q, 1e-3, control_dt=np.float32(2e-3), weighted=False,
                            bands=())
    b = js.simulate_metrics(CAR, controllers.skyhook(3000.0), q, 1e-3, control_dt=2e-3, weighted=False, bands=())
    np.testing.assert_array_equal(a["heave_acc_rms"], b["heave_acc_rms"])


@pytest.mark.parametrize("call, names", [
    (lambda: metrics.band_power(np.linspace(0, 50, 51), np.ones(51), 20.0, 10.0), ("f_lo", "20.0", "f_hi", "10.0")),
    (lambda: metrics.band_rms(np.linspace(0, 50, 51), np.ones(51), 5.0, 5.0), ("f_lo", "f_hi", "5.0")),
    (lambda: metrics.band_sos(20.0, 10.0, 1000.0), ("f_lo", "20.0", "f_hi", "10.0")),
    (lambda: js.simulate_metrics(CAR, controllers.passive(), np.zeros((101, 4)), 1e-3, bands=((0, 5), (0, 5))),
     ("bands", "[0, 5]")),
])
def test_bands_must_be_nonempty_and_distinct(call, names):
    with raises_naming(ValueError, *names):
        call()


@pytest.fixture(scope="module")
def skyhook_problem():
    return tune.make_problem("skyhook", ("c_sky",), duration=0.5, warmup=0.1, batch=2, n_val=2)


@pytest.mark.parametrize("kwargs, error, names", [
    (dict(learning_rate=-0.1), ValueError, ("learning_rate", "-0.1")),
    (dict(learning_rate=float("nan")), ValueError, ("learning_rate", "nan")),
    (dict(mode="fast"), ValueError, ("mode", "'fast'")),
    (dict(eval_every=0), ValueError, ("eval_every", "0")),
    (dict(checkpoint_every_steps=0), ValueError, ("checkpoint_every_steps", "0")),
    (dict(steps=-3), ValueError, ("steps", "-3")),
    (dict(steps="2"), ValueError, ("steps", "'2'")),
])
def test_tune_checks_its_arguments_before_compiling(skyhook_problem, kwargs, error, names, tmp_path):
    kwargs = dict(kwargs)
    steps = kwargs.pop("steps", 1)
    with raises_naming(error, *names):
        tune.tune(skyhook_problem, steps, str(tmp_path), progress=False, **kwargs)
    assert not (tmp_path / "checkpoint.npz").exists()


def test_tune_refuses_a_problem_that_is_not_one():
    with raises_naming(TypeError, "problem", "'skyhook'"):
        tune.tune("skyhook", 1)


def test_recipe_error_points_at_the_vehicle_key_that_broke_the_car(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text('[tune]\nfamily = "skyhook"\nparameters = ["c_sky"]\n[vehicle]\nc1 = 300.0\n')
    with raises_naming(ValueError, "r.toml:5", "vehicle.c1", "300"):
        tune.controller_from_recipe(tune.load_recipe(str(path)))


def test_plot_refuses_a_summary_that_is_not_a_sweeps(tmp_path):
    from jaxsusp.sweep_plots import plot_sweep

    (tmp_path / "summary.csv").write_text("controller,speed,heave_acc_rms\npassive,20,0.6\n")
    with raises_naming(ValueError, "summary.csv", "road_class"):
        plot_sweep(str(tmp_path))


@pytest.mark.parametrize("kwargs, error, names", [
    (dict(names="c_sky"), TypeError, ("names", "'c_sky'")),
    (dict(speeds=20.0), TypeError, ("speeds", "20.0")),
    (dict(seed=-1), ValueError, ("seed", "-1")),
    (dict(seed="a"), ValueError, ("seed", "'a'")),
    (dict(controller=controllers.lqr()), TypeError, ("controller", "LQR", "skyhook")),
])
def test_make_problem_refuses_odd_arguments(kwargs, error, names):
    kw = dict(names=("c_sky",), duration=0.5, warmup=0.1, batch=2, n_val=2)
    kw.update(kwargs)
    with raises_naming(error, *names):
        tune.make_problem("skyhook", **kw)


@pytest.mark.parametrize("call, error, names", [
    (lambda: js.simulate(CAR, controllers.Passive, np.zeros((11, 4)), 1e-3), TypeError, ("controller", "Passive")),
    (lambda: js.simulate(CAR, controllers.passive(), np.zeros((11, 4)) > 0, 1e-3), ValueError, ("q", "bool")),
    (lambda: road.iso8608(0, "C", 20.0, 0.5, 1e-3), TypeError, ("key", "0")),
    (lambda: road.iso8608(jax.random.split(KEY, 3), "C", 20.0, 0.5, 1e-3), TypeError, ("key", "(3, 2)")),
])
def test_simulate_and_roads_name_a_wrong_kind_of_input(call, error, names):
    with raises_naming(error, *names):
        call()


def test_road_keys_of_both_kinds_still_pass():
    # the single key's road is the program of test_road_durations_of_whole_steps_still_pass
    a = road.iso8608(jax.random.PRNGKey(3), "C", 20.0, 0.5, 1e-3)
    b = jax.vmap(lambda k: road.iso8608(k, "C", 20.0, 0.2, 1e-3))(jax.random.split(jax.random.key(3), 2))
    assert a.shape == (501, 4) and b.shape == (2, 201, 4)


@pytest.mark.slow
def test_summary_names_swapped_or_wrong_arguments():
    traj = js.simulate(CAR, controllers.passive(), np.zeros((101, 4)), 1e-3)
    with pytest.raises(TypeError, match=r"\btraj\b"):
        metrics.summary(CAR, traj)
    with pytest.raises(TypeError, match=r"\bparams\b"):
        metrics.summary(traj, None)
    with pytest.raises(TypeError, match=r"\bweighted\b"):
        metrics.summary(traj, CAR, weighted="no")
    assert metrics.summary(traj, CAR, weighted=False)["heave_acc_rms"].shape == ()    # the right order runs


def test_loss_weights_all_zero_and_repeated_speeds_are_refused(tmp_path):
    zero = {n: 0.0 for n in ("heave", "pitch", "roll", "travel", "tyre", "force", "force_rate")}
    with raises_naming(ValueError, "LossWeights"):
        tune.check_weights(tune.LossWeights(**zero))
    with raises_naming(ValueError, "speeds", "20.0"):
        tune.make_problem("skyhook", ("c_sky",), speeds=(20.0, 20.0), duration=0.5, warmup=0.1, batch=2, n_val=2)
    path = tmp_path / "r.toml"
    path.write_text('[tune]\nfamily = "skyhook"\nparameters = ["c_sky"]\n[roads]\nspeeds = [20.0, 20.0]\n')
    with raises_naming(ValueError, "r.toml:5", "roads.speeds", "20.0"):
        tune.load_recipe(str(path))


def test_sample_rates_may_be_concrete_jax_scalars():
    x = jax.numpy.sin(jax.numpy.arange(2000) * 0.05)
    np.testing.assert_array_equal(metrics.weight(x, jax.numpy.asarray(1000.0), "Wk"), metrics.weight(x, 1000.0, "Wk"))
    f, p = metrics.welch(x, jax.numpy.asarray(1000.0), nperseg=256)
    assert p.shape == (129,) and float(f[1]) == pytest.approx(1000.0 / 256)


def test_corrupt_tuned_parameters_name_the_file(tmp_path):
    (tmp_path / "tuned_parameters.json").write_text("{not json")
    with raises_naming(ValueError, "tuned_parameters.json"):
        tune.load_tuned(str(tmp_path))
