"""Bad input a user might give is refused with a message naming the parameter, before compiling.

Each case here was once accepted silently (a wrong result or NaN) or failed deep inside jax with a
message that did not name the parameter (found by probing the public API, 2026-12-17).
"""

import jax
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import controllers, metrics, road, tune

KEY = jax.random.PRNGKey(0)
CAR = js.VehicleParams.paper()


@pytest.mark.parametrize("call, error, match", [
    # 'False' is truthy: it used to select the ideal law
    (lambda: controllers.skyhook(3000.0, ideal="False"), TypeError, r"skyhook\.ideal = 'False' must be a bool"),
    (lambda: controllers.skyhook(3000.0, ideal=1), TypeError, r"skyhook\.ideal = 1 must be a bool"),
    (lambda: controllers.skyhook(None), TypeError, r"skyhook\.c_sky = None .*must be a real number"),
    (lambda: controllers.skyhook(3000 + 1j), TypeError, r"skyhook\.c_sky = .*complex.*real number"),
    (lambda: controllers.skyhook(model="paper"), TypeError, r"skyhook model = 'paper' must be a jaxsusp\.VehicleParams"),
    (lambda: controllers.lqr("paper"), TypeError, r"lqr params = 'paper' must be a jaxsusp\.VehicleParams"),
    (lambda: controllers.lqr(tyre_defl=None), TypeError, r"lqr\.tyre_defl = None"),
    (lambda: controllers.lqr(model_actuator_tau="ideal"), ValueError, r"lqr\.model_actuator_tau = 'ideal'; allowed"),
    (lambda: controllers.psmc(k1=[4 + 1j, 4, 4]), TypeError, r"psmc\.k1 = .*complex"),
    (lambda: controllers.psmc(model="x"), TypeError, r"psmc model = 'x' must be a jaxsusp\.VehicleParams"),
    (lambda: controllers.psmc(stats_after="late").validate(), ValueError, r"psmc\.stats_after = 'late' must be a finite"),
    (lambda: controllers.psmc(stats_after=-1.0).validate(), ValueError, r"psmc\.stats_after = -1\.0 must be a finite"),
    (lambda: controllers.psmc(stats_after=float("nan")).validate(), ValueError, r"psmc\.stats_after = nan"),
])
def test_controller_factories_name_the_bad_argument(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_good_controller_arguments_still_pass():
    assert controllers.skyhook(3000.0, ideal=True).name == "skyhook-ideal"
    assert controllers.skyhook(np.float32(3000.0), ideal=np.bool_(False)).name == "skyhook"
    assert controllers.psmc(stats_after=2).validate().stats_after == 2
    assert controllers.lqr(model_actuator_tau=None).validate().name == "lqr"


@pytest.mark.parametrize("call, match", [
    (lambda: road.iso8608(KEY, "C", 20.0, 0.5, 1.0), r"duration = 0\.5 s is shorter than one step of dt = 1 s"),
    # rounding used to make this a 0.6 s road; the random roads take whole steps only, as the CLI
    (lambda: road.iso8608(KEY, "C", 20.0, 0.5, 0.3), r"duration = 0\.5 s is not a whole number of steps"),
    (lambda: road.iso8608(KEY, "C", 20.0, 1.0005, 1e-3), r"duration = 1\.0005 s is not a whole number of steps"),
    (lambda: road.bump(0.05, 2.0, 20.0, 0.504, 1e-2), r"duration = 0\.504 s is 0\.8% away"),
    (lambda: road.time_grid(0.504, 1e-2), r"duration = 0\.504 s"),
    (lambda: road.iso8608_stream(jax.random.split(KEY, 2), "C", 20.0, 0.504, 1e-2), r"duration = 0\.504 s"),
    (lambda: road.from_profile(np.linspace(0, 20, 21), np.zeros(21) + 0.05j, 10.0, 0.2, 1e-3),
     r"height has dtype complex; allowed: real"),
    (lambda: road.from_profile(np.array(["a"] * 21), np.zeros(21), 10.0, 0.2, 1e-3),
     r"distance has dtype <U1; allowed: a 1-D array of real numbers"),
])
def test_roads_refuse_a_duration_they_would_round_and_complex_heights(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_road_durations_of_whole_steps_still_pass():
    assert road.iso8608(KEY, "C", 20.0, 0.5, 1e-3).shape == (501, 4)
    assert road.bump(0.05, 2.0, 20.0, 0.3, 1e-3).shape == (301, 4)
    assert road.from_profile(np.linspace(0, 20, 21), np.zeros(21), 10.0, 0.2, 1e-3).shape == (201, 4)
    # distance / speed is seldom a whole number of steps: an event rounds where that changes it by <= 0.1 %
    assert road.bump(0.05, 2.0, 30.0, 20.0 / 30.0, 1e-3).shape == (668, 4)


@pytest.mark.parametrize("call, match", [
    (lambda: CAR.equivalent_linear(-0.1), r"v_rms = -0\.1 must be finite and > 0"),
    (lambda: CAR.equivalent_linear(0.0), r"v_rms = 0\.0 must be finite and > 0"),
    (lambda: CAR.equivalent_linear(0.2, d_rms=float("nan")), r"d_rms = nan must be finite and >= 0"),
    (lambda: js.modal_frequencies(CAR.replace(m=-1.0)), r"m"),
    (lambda: js.linearize(CAR.replace(m=-1.0)), r"m"),
])
def test_car_functions_refuse_an_invalid_car(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_simulate_checks_the_time_grid_before_compiling():
    q = np.zeros((201, 4))
    with pytest.raises(ValueError, match=r"control_dt = 0\.003 s does not divide the run \(200 steps = 0\.2 s of "
                                         r"dt = 0\.001 s\) into whole control periods"):
        js.simulate(CAR, controllers.skyhook(3000.0), q, 1e-3, control_dt=3e-3)
    with pytest.raises(ValueError, match=r"control_dt = 0\.003 s does not divide the run"):
        js.simulate_metrics(CAR, controllers.skyhook(3000.0), q, 1e-3, control_dt=3e-3)
    for fn in (js.simulate, js.simulate_metrics):
        with pytest.raises(ValueError, match=r"dt = None must be a positive finite number of seconds"):
            fn(CAR, controllers.passive(), q, None)


def test_simulate_accepts_a_float32_control_period():
    """np.float32(2e-3) / 1e-3 = 2.0000001: still the whole multiple meant."""
    q = np.zeros((201, 4))
    a = js.simulate_metrics(CAR, controllers.skyhook(3000.0), q, 1e-3, control_dt=np.float32(2e-3), weighted=False,
                            bands=())
    b = js.simulate_metrics(CAR, controllers.skyhook(3000.0), q, 1e-3, control_dt=2e-3, weighted=False, bands=())
    np.testing.assert_array_equal(a["heave_acc_rms"], b["heave_acc_rms"])


@pytest.mark.parametrize("call, match", [
    (lambda: metrics.band_power(np.linspace(0, 50, 51), np.ones(51), 20.0, 10.0), r"f_lo = 20\.0 must be < f_hi = 10\.0"),
    (lambda: metrics.band_rms(np.linspace(0, 50, 51), np.ones(51), 5.0, 5.0), r"f_lo = 5\.0 must be < f_hi = 5\.0"),
    (lambda: metrics.band_sos(20.0, 10.0, 1000.0), r"f_lo = 20\.0 must be < f_hi = 10\.0"),
    (lambda: js.simulate_metrics(CAR, controllers.passive(), np.zeros((101, 4)), 1e-3, bands=((0, 5), (0, 5))),
     r"\[0, 5\] is given twice \(bands 0 and 1\); allowed: each band once"),
])
def test_bands_must_be_nonempty_and_distinct(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@pytest.fixture(scope="module")
def skyhook_problem():
    return tune.make_problem("skyhook", ("c_sky",), duration=0.5, warmup=0.1, batch=2, n_val=2)


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(learning_rate=-0.1), ValueError, r"learning_rate = -0\.1 must be a finite number > 0"),
    (dict(learning_rate=float("nan")), ValueError, r"learning_rate = nan"),
    (dict(mode="fast"), ValueError, r"mode = 'fast'; allowed: 'auto', 'reverse' or 'forward'"),
    (dict(eval_every=0), ValueError, r"eval_every = 0 must be an integer >= 1"),
    (dict(checkpoint_every_steps=0), ValueError, r"checkpoint_every_steps = 0 must be an integer >= 1"),
    (dict(steps=-3), ValueError, r"steps = -3 must be an integer >= 0"),
    (dict(steps="2"), ValueError, r"steps = '2' must be an integer >= 0"),
])
def test_tune_checks_its_arguments_before_compiling(skyhook_problem, kwargs, error, match, tmp_path):
    kwargs = dict(kwargs)
    steps = kwargs.pop("steps", 1)
    with pytest.raises(error, match=match):
        tune.tune(skyhook_problem, steps, str(tmp_path), progress=False, **kwargs)
    assert not (tmp_path / "checkpoint.npz").exists()


def test_tune_refuses_a_problem_that_is_not_one():
    with pytest.raises(TypeError, match=r"problem = 'skyhook' must be a TuningProblem"):
        tune.tune("skyhook", 1)


def test_recipe_error_points_at_the_vehicle_key_that_broke_the_car(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text('[tune]\nfamily = "skyhook"\nparameters = ["c_sky"]\n[vehicle]\nc1 = 300.0\n')
    with pytest.raises(ValueError, match=r"r\.toml:5: vehicle\.c1: .*c1 = 300"):
        tune.controller_from_recipe(tune.load_recipe(str(path)))


def test_plot_refuses_a_summary_that_is_not_a_sweeps(tmp_path):
    from jaxsusp.sweep_plots import plot_sweep

    (tmp_path / "summary.csv").write_text("controller,speed,heave_acc_rms\npassive,20,0.6\n")
    with pytest.raises(ValueError, match=r"summary\.csv has no column road_class: not the summary of a jaxsusp sweep"):
        plot_sweep(str(tmp_path))


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(names="c_sky"), TypeError, r"names = 'c_sky' must be a sequence of parameter names, e\.g\. \['c_sky'\]"),
    (dict(speeds=20.0), TypeError, r"speeds = 20\.0 must be a sequence of speeds"),
    (dict(seed=-1), ValueError, r"seed = -1 must be an integer >= 0"),
    (dict(seed="a"), ValueError, r"seed = 'a' must be an integer >= 0"),
    (dict(controller=controllers.lqr()), TypeError, r"controller = LQR does not belong to family 'skyhook'"),
])
def test_make_problem_refuses_odd_arguments(kwargs, error, match):
    kw = dict(names=("c_sky",), duration=0.5, warmup=0.1, batch=2, n_val=2)
    kw.update(kwargs)
    with pytest.raises(error, match=match):
        tune.make_problem("skyhook", **kw)


@pytest.mark.parametrize("call, error, match", [
    (lambda: js.simulate(CAR, controllers.Passive, np.zeros((11, 4)), 1e-3), TypeError,
     r"controller = Passive"),
    (lambda: js.simulate(CAR, controllers.passive(), np.zeros((11, 4)) > 0, 1e-3), ValueError,
     r"q has dtype bool; allowed: road heights \[m\]"),
    (lambda: road.iso8608(0, "C", 20.0, 0.5, 1e-3), TypeError, r"key = 0 must be one jax\.random key"),
    (lambda: road.iso8608(jax.random.split(KEY, 3), "C", 20.0, 0.5, 1e-3), TypeError,
     r"key = uint32 \(3, 2\) must be one jax\.random key"),
])
def test_simulate_and_roads_name_a_wrong_kind_of_input(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_road_keys_of_both_kinds_still_pass():
    a = road.iso8608(jax.random.PRNGKey(3), "C", 20.0, 0.2, 1e-3)
    b = jax.vmap(lambda k: road.iso8608(k, "C", 20.0, 0.2, 1e-3))(jax.random.split(jax.random.key(3), 2))
    assert a.shape == (201, 4) and b.shape == (2, 201, 4)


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
    with pytest.raises(ValueError, match=r"LossWeights: every weight .* is 0, so the loss is identically 0"):
        tune.check_weights(tune.LossWeights(**zero))
    with pytest.raises(ValueError, match=r"speeds = \(20\.0, 20\.0\) names a speed twice"):
        tune.make_problem("skyhook", ("c_sky",), speeds=(20.0, 20.0), duration=0.5, warmup=0.1, batch=2, n_val=2)
    path = tmp_path / "r.toml"
    path.write_text('[tune]\nfamily = "skyhook"\nparameters = ["c_sky"]\n[roads]\nspeeds = [20.0, 20.0]\n')
    with pytest.raises(ValueError, match=r"r\.toml:5: roads\.speeds: 20\.0 is given twice"):
        tune.load_recipe(str(path))


def test_sample_rates_may_be_concrete_jax_scalars():
    x = jax.numpy.sin(jax.numpy.arange(2000) * 0.05)
    np.testing.assert_array_equal(metrics.weight(x, jax.numpy.asarray(1000.0), "Wk"), metrics.weight(x, 1000.0, "Wk"))
    f, p = metrics.welch(x, jax.numpy.asarray(1000.0), nperseg=256)
    assert p.shape == (129,) and float(f[1]) == pytest.approx(1000.0 / 256)


def test_corrupt_tuned_parameters_name_the_file(tmp_path):
    (tmp_path / "tuned_parameters.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"tuned_parameters\.json.*not valid JSON"):
        tune.load_tuned(str(tmp_path))
