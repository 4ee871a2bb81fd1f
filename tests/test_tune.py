"""Gradient tuning through rollouts: gradients per parameter group, a known 1-D optimum, the article's
PSMC improved, a gradient-free baseline beaten, checkpoints resumed exactly, recipes validated."""

import dataclasses
import json
import math
import glob
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import tune
from jaxsusp.config import ConfigError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def small(family, names, **kw):
    base = dict(duration=3.0, warmup=1.0, batch=8, n_val=8, speeds=(15.0, 25.0), checkpoint_every=100)
    base.update(kw)
    return tune.make_problem(family, names, **base)


@pytest.mark.slow
@pytest.mark.parametrize("family, names", [
    ("skyhook", ("c_sky", "vehicle.c1")),
    ("lqr", ("w_acc", "w_tyre")),
    ("psmc", ("k1", "k0", "T", "R", "eta", "eps", "rate", "centres", "widths", "ref_hz")),
    ("passive", ("vehicle.c1", "vehicle.ks")),
])
def test_loss_gradient_matches_finite_differences(family, names):
    # LQR with the force-rate penalty active (its RMS rate is ~100 kN/s), so that term is checked too
    extra = dict(weights=tune.LossWeights(force_rate=1.0, force_rate_limit=3e4)) if family == "lqr" else {}
    p = small(family, names, duration=2.0, warmup=0.5, batch=4, speeds=(20.0,), checkpoint_every=200, **extra)
    stream, scale = tune._roads(p, jax.random.PRNGKey(3), p.batch)
    raw = {n: 0.1 * jax.random.normal(jax.random.PRNGKey(i), jnp.shape(v)) for i, (n, v) in
           enumerate(tune.initial_raw(p).items())}
    # compiled whole (as the tuner's programs are): the controller design (LQR's Riccati iterations,
    # PSMC's factory) is then one program, not hundreds of eager operations and their gradients
    f = jax.jit(lambda r: tune.loss_and_metrics(p, r, stream, scale)[0])
    g = jax.jit(jax.grad(f))(raw)
    for n in names:                    # a directional derivative per parameter group
        d = jax.random.normal(jax.random.PRNGKey(99), jnp.shape(raw[n]))
        h = 1e-6
        plus = dict(raw, **{n: raw[n] + h * d})
        minus = dict(raw, **{n: raw[n] - h * d})
        fd = (f(plus) - f(minus)) / (2 * h)
        np.testing.assert_allclose(float(jnp.sum(g[n] * d)), float(fd), rtol=2e-3, atol=1e-9, err_msg=n)
    # forward mode agrees with reverse mode (not for PSMC's 79 scalars: one tangent each would make this
    # the suite's slowest test; bench_gradient.py compares the two modes on PSMC at 4-64 parameters)
    if family != "psmc":
        _, gf = jax.jit(lambda r: tune.gradient(p, r, stream, scale, "forward"))(raw)
        for n in names:
            np.testing.assert_allclose(gf[n], g[n], rtol=1e-6, atol=1e-12, err_msg=n)


@pytest.mark.slow
def test_skyhook_gradient_tuning_finds_the_grid_optimum():
    # deterministic descent on fixed roads, compared with a dense grid over c_sky on the same roads
    p = small("skyhook", ("c_sky",), fixed_roads=True, batch=4, n_val=4)     # tuned 1910, grid optimum 2000 +- 225
    res = tune.tune(p, 40, learning_rate=0.1, eval_every=40, progress=False, mode="forward")
    stream, scale = tune._roads(p, tune._train_key(p, 0), p.batch)
    grid = np.linspace(500.0, 12000.0, 47)
    # the loss program tune() compiled for its validation (loss_and_metrics on as many roads as these)
    tuner = tune.Tuner(p)
    value = lambda r: tuner.value(r, stream, scale)[0]  # noqa: E731
    c0 = float(p.base_controller.c_sky)
    losses = [float(value({"c_sky": jnp.asarray(math.log(math.expm1(c / c0)) - tune._C0)})) for c in grid]
    best = grid[int(np.argmin(losses))]
    tuned = float(res["controller"].c_sky)
    assert abs(tuned - best) <= 0.05 * best + (grid[1] - grid[0]) / 2, (tuned, best)
    assert float(value(res["raw"])) <= min(losses) + 1e-3 * abs(min(losses))


@pytest.mark.slow
def test_psmc_tuning_beats_the_article_parameters():
    p = small("psmc", ("k1", "k0", "R", "eta", "eps", "ref_hz"), batch=8, n_val=16)
    res = tune.tune(p, 15, learning_rate=0.15, eval_every=15, progress=False)   # loss ratio 0.16 at 15 steps
    before, after = res["before"], res["after"]
    assert after["loss"] < 0.8 * before["loss"], (before["loss"], after["loss"])
    assert after["susp_defl_peak"] < 0.08 and after["tyre_load_ratio"] < before["tyre_load_ratio"]
    assert after["force_peak"] <= 3000.0 + 1e-6


@pytest.mark.slow
def test_gradient_beats_random_search_at_equal_rollouts():
    p = small("psmc", ("k1", "R", "eps", "ref_hz"), batch=8, n_val=16)
    steps = 8                                  # validation loss 27 against random search's 68
    grad = tune.tune(p, steps, learning_rate=0.15, eval_every=steps, progress=False, mode="reverse")
    # random search: one candidate per gradient step (a gradient costs more than a forward pass, so
    # this gives the baseline *more* rollouts per unit of compute, not fewer)
    rs = tune.random_search(p, steps, spread=1.0)
    assert grad["after"]["loss"] < rs["val"], (grad["after"]["loss"], rs["val"])


@pytest.mark.slow
def test_checkpoint_resumes_exactly(tmp_path):
    # the roads and scan chunks of the finite-difference test: its compiled passive reference
    p = small("skyhook", ("c_sky",), duration=2.0, warmup=0.5, batch=4, speeds=(20.0,), checkpoint_every=200)
    full = tune.tune(p, 6, str(tmp_path / "full"), learning_rate=0.1, eval_every=3, progress=False,
                     mode="reverse", checkpoint_every_steps=1)
    part = str(tmp_path / "part")
    tune.tune(p, 3, part, learning_rate=0.1, eval_every=3, progress=False, mode="reverse", checkpoint_every_steps=1)
    resumed = tune.tune(p, 6, part, learning_rate=0.1, eval_every=3, progress=False, mode="reverse",
                        checkpoint_every_steps=1)
    np.testing.assert_array_equal(np.asarray(full["raw"]["c_sky"]), np.asarray(resumed["raw"]["c_sky"]))
    assert [h["train"] for h in full["history"]] == [h["train"] for h in resumed["history"]]


def test_nan_gradient_stops_with_the_step_named():
    p = small("skyhook", ("c_sky",), duration=2.0, warmup=0.5, batch=4, speeds=(20.0,), checkpoint_every=200)
    tuner = tune.Tuner(p)
    state = tuner.init()
    state["raw"] = {"c_sky": jnp.asarray(jnp.nan)}
    # the step that failed, numbered as in the history and the loss curve (1 for the first); a
    # ValueError, so the command line prints it as one line
    with pytest.raises(tune.NonFiniteError, match=r"step 1: non-finite") as e:
        tuner.step(state, "reverse")
    assert isinstance(e.value, ValueError) and isinstance(e.value, FloatingPointError)


def test_tuners_share_programs_across_loss_weights_and_never_reuse_stale_ones():
    import dataclasses

    p = tune.make_problem("skyhook", ("c_sky",), duration=1.0, warmup=0.2, batch=2, n_val=2)
    w = p.weights
    # the field order is part of the checkpoints' identity strings: runs written before resume
    assert tune.weights_identity(w) == (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.08, 1.0 / 3.0, 3000.0)
    assert tune.weights_identity(dataclasses.replace(w, force_rate=1.0)) == (
        1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.08, 1.0 / 3.0, 3000.0, 1.0, 1e5)      # appended fields in use
    other = dataclasses.replace(p, weights=dataclasses.replace(w, tyre_bound=0.2, tyre=10.0, heave=2.0))
    key = tune._ProgramKey
    # equal programs: the same problem, or other weight values (arguments of the programs)
    assert key(p) == key(dataclasses.replace(p)) and hash(key(p)) == hash(key(other)) and key(p) == key(other)
    # different programs: a static limit, a parameter value, a tuned name, a duration
    assert key(p) != key(dataclasses.replace(p, weights=dataclasses.replace(w, travel_limit=0.05)))
    ctrl = p.base_controller.replace(c_sky=p.base_controller.c_sky * 2)
    assert key(p) != key(dataclasses.replace(p, base_controller=ctrl))
    assert key(p) != key(dataclasses.replace(p, names=("vehicle.c1",)))
    assert key(p) != key(dataclasses.replace(p, duration=2.0))
    # the shared program computes each problem's own loss
    raw = {"c_sky": jnp.asarray(0.3)}
    for q in (p, other):
        tuner = tune.Tuner(q)
        got = float(tuner.value(raw, tuner.val_stream, tuner.val_scale)[0])
        m = tune.evaluate(q, *tune.apply(q, raw), tuner.val_stream)
        want = float(tune.loss_from_metrics(q, m, tuner.val_scale))
        np.testing.assert_allclose(got, want, rtol=1e-10)
    assert got != float(tune.loss_from_metrics(p, m, tuner.val_scale))


@pytest.mark.slow
def test_auto_mode_does_not_try_forward_mode_where_its_floor_loses():
    assert tune.forward_mode_can_win(1, 0.1, 0.45) and not tune.forward_mode_can_win(11, 0.1, 0.6)
    # 60 fuzzy centres and widths: forward mode's floor is 61 loss evaluations, reverse mode ~5
    # (0.4 s: two whole checkpoint chunks of 200 steps; a remainder chunk is compiled as a second body)
    p = tune.make_problem("psmc", ("centres", "widths"), duration=0.4, warmup=0.1, batch=2, n_val=2)
    tuner = tune.Tuner(p, mode="auto")
    stream, scale = tune._roads(p, tune._train_key(p, 0), p.batch)
    assert tuner.choose_mode(tune.initial_raw(p), stream, scale) == "reverse"
    assert set(tuner.timings) == {"reverse"} and "60 tangents" in tuner.skipped


def test_recipes_load_and_errors_name_key_and_line(tmp_path):
    names = sorted(os.path.basename(f) for f in glob.glob(os.path.join(ROOT, "tuning", "*.toml")))
    assert {"psmc_article_road.toml", "skyhook_csky.toml", "pareto_fronts.toml", "psmc_actuator_lag.toml"} <= set(names)
    for name in names:
        r = tune.load_recipe(os.path.join(ROOT, "tuning", name))
        assert r["tune"]["parameters"]
    problem, _ = tune.problem_from_recipe(tune.load_recipe(os.path.join(ROOT, "tuning", "psmc_actuator_lag.toml")))
    assert float(problem.base_vehicle.actuator_tau) == 0.01 and "T" in problem.names
    assert float(problem.base_controller.model.actuator_tau) == 0.0          # the article's law
    aware, _ = tune.problem_from_recipe(tune.load_recipe(os.path.join(ROOT, "tuning", "psmc_lag_aware.toml")))
    assert float(aware.base_controller.model.actuator_tau) == 0.01           # predicts the car's lag
    bad = tmp_path / "bad.toml"
    bad.write_text("[tune]\nfamily = 'skyhook'\nparameters = ['c_sky', 'Q']\n")
    with pytest.raises(ConfigError, match=r"bad\.toml:3: tune\.parameters: cannot tune 'Q' for skyhook"):
        tune.load_recipe(str(bad))
    bad.write_text("[tune]\nfamily = 'skyhook'\nparameters = ['c_sky']\n[roads]\nspeeds = [20.0]\nbatchsize = 3\n")
    with pytest.raises(ConfigError, match=r"bad\.toml:6: roads\.batchsize: unknown key"):
        tune.load_recipe(str(bad))


@pytest.mark.slow
def test_pareto_front_small(tmp_path):
    from jaxsusp import pareto

    recipe = tmp_path / "r.toml"     # 2 s: whole checkpoint chunks (no remainder chunk to compile)
    recipe.write_text("[tune]\nfamily = 'skyhook'\nparameters = ['c_sky']\nsteps = 3\nlearning_rate = 0.2\n"
                      "mode = 'forward'\n[roads]\nspeeds = [20.0]\nduration = 2.0\nwarmup = 0.5\nbatch = 4\n"
                      "validation = 8\n")
    # a front cut short after its first point, then run again in full: the finished point is not
    # retuned (its checkpoint is not rewritten) and gives the same row
    first = pareto.run_pareto(str(recipe), str(tmp_path / "o"), bounds=(0.3,), families=("passive",),
                              progress=False)
    ckpt = tmp_path / "o" / "points" / "passive_tyre0.3" / "checkpoint.npz"
    stamp = os.stat(ckpt).st_mtime_ns
    rows = pareto.run_pareto(str(recipe), str(tmp_path / "o"), bounds=(0.3, 0.5), families=("passive", "skyhook"),
                             progress=False)
    assert os.stat(ckpt).st_mtime_ns == stamp
    assert rows[:1] == first
    assert [(r["family"], r["tyre_bound"]) for r in rows] == [("passive", 0.3), ("passive", 0.5),
                                                              ("skyhook", 0.3), ("skyhook", 0.5)]
    assert all(np.isfinite(r["comfort_ratio"]) and r["tyre_load_ratio"] > 0 for r in rows)
    for f in ("pareto.csv", "pareto_tyre_load.png", "pareto_travel.png"):
        assert os.path.getsize(tmp_path / "o" / f) > 0
    table = np.genfromtxt(tmp_path / "o" / "pareto.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    np.testing.assert_allclose(table["heave_wk_ratio"], [r["heave_wk_ratio"] for r in rows], rtol=1e-12)
    # another learning rate into the same directory: refused by the points' checkpoints (it once
    # relabelled the finished points' results with the new rate)
    recipe.write_text(recipe.read_text().replace("learning_rate = 0.2", "learning_rate = 0.5"))
    with pytest.raises(ValueError, match="learning_rate: 0.2 there, 0.5 here"):
        pareto.run_pareto(str(recipe), str(tmp_path / "o"), bounds=(0.3,), families=("passive",), progress=False)


def test_pareto_front_passes_every_road_setting_and_checks_its_bounds(tmp_path, monkeypatch):
    from jaxsusp import pareto

    recipe = tune.load_recipe(_recipe(tmp_path, BASE.replace("checkpoint_every = 100", "checkpoint_every = 100\n"
                                                                                      "truncate = true")))
    for bad in ((0.0,), (1.0,), (0.3, 1.5), ()):
        with pytest.raises(ValueError, match="bounds"):
            pareto.pareto_front(recipe, bad, ("passive",), progress=False)
    seen = {}

    def spy(family, names, **kw):
        seen.update(kw)
        raise StopIteration

    monkeypatch.setattr(pareto, "make_problem", spy)
    with pytest.raises(StopIteration):
        pareto.pareto_front(recipe, (0.3,), ("passive",), progress=False)
    assert seen["truncate"] is True and seen["warmup"] == 0.2 and seen["checkpoint_every"] == 100


# ------------------------------------------------------------- problems checked before compiling


def fake(family, names, **kw):
    """A TuningProblem without make_problem's compiled passive reference (unit reference)."""
    car = kw.pop("vehicle", None) or tune.VehicleParams.paper()
    ctrl = kw.pop("controller", None) or tune.start_controller(family, car)
    base = dict(duration=1.0, warmup=0.2, batch=2, n_val=2, speeds=(20.0,), checkpoint_every=100)
    base.update(kw)
    ref = {a: {s: 1.0 for s in base["speeds"]} for a in ("heave", "pitch", "roll")}
    return tune.TuningProblem(family=family, names=tuple(names), base_vehicle=car, base_controller=ctrl,
                              weights=tune.LossWeights(), reference=ref, **base)


@pytest.mark.parametrize("names", [("vehicle.c1",), ("vehicle.c2",), ("vehicle.c1", "vehicle.c2")])
def test_tuned_damper_keeps_c2_below_c1_for_any_raw(names):
    p = fake("passive", names)
    assert {n: float(v) for n, v in zip(names, (tune._get(tune.apply(p, tune.initial_raw(p)), n) for n in names))} \
        == {n: float(tune._get((p.base_vehicle, None), n)) for n in names}            # the start at r = 0
    for r in (-60.0, -8.0, 3.0, 60.0):
        for i in range(len(names)):
            raw = {n: jnp.asarray(r if j == i else -r) for j, n in enumerate(names)}
            v, _ = tune.apply(p, raw)
            assert float(v.c2) <= float(v.c1) and float(v.c2) >= 0, (raw, float(v.c1), float(v.c2))
            v.validate()
    # a skyhook's model follows the plant's damper
    sky = fake("skyhook", ("vehicle.c1",))
    v, c = tune.apply(sky, {"vehicle.c1": jnp.asarray(-40.0)})
    assert float(c.model.c1) == float(v.c1) >= float(v.c2)


def test_tuned_parameters_are_validated_with_the_step_named():
    p = fake("passive", ("vehicle.c3",))
    tune.checked_apply(p, tune.initial_raw(p), 3)
    # c3 x e^12: the regularised damper's slope at rest is too stiff for dt
    with pytest.raises(tune.TuningError, match=r"step 7: the tuned parameters left their valid range: dt = "):
        tune.checked_apply(p, {"vehicle.c3": jnp.asarray(12.0)}, 7)


def test_make_problem_rejects_starts_it_cannot_tune_before_compiling():
    sky = tune.controllers.skyhook
    cases = [(("skyhook", ()), {}, "names is empty"),
             (("skyhook", ("c_sky", "c_sky")), {}, "named twice"),
             (("skyhook", ("c_sky",)), dict(controller=sky(-3000.0, u_max=3000.0)), "skyhook.c_sky = -3000"),
             (("skyhook", ("c_sky",)), dict(controller=sky(0.0)), "c_sky starts at 0; allowed: a start > 0"),
             (("skyhook", ("c_sky",)), dict(controller=sky(3000.0, u_max=-5.0)), "skyhook.u_max = -5"),
             (("lqr", ("w_tyre",)), dict(controller=tune.controllers.lqr(tyre_defl=0.0)), "w_tyre starts at 0"),
             (("passive", ("vehicle.c1",)), dict(vehicle=tune.VehicleParams.paper().replace(c1=jnp.asarray(350.0))),
              "vehicle.c1 = 350 starts at or below c2 = 350"),
             (("passive", ("vehicle.c2",)), dict(vehicle=tune.VehicleParams.paper().replace(c2=jnp.asarray(0.0))),
              r"vehicle.c2 = 0 starts outside \(0, c1 = 1600\)"),
             (("skyhook", ("c_sky",)), dict(speeds=()), "speeds = "),
             (("skyhook", ("c_sky",)), dict(speeds=(15.0, 25.0), batch=1), "batch = 1 must be an integer >= 2"),
             (("skyhook", ("c_sky",)), dict(weights=tune.LossWeights(tyre_bound=1.5)), "tyre_bound = 1.5 is out of"),
             ]
    for args, kw, match in cases:
        with pytest.raises(ValueError, match=match):
            tune.make_problem(*args, **kw)
    # names=None is the family's first parameter (checked further, up to the speeds), () is refused
    with pytest.raises(ValueError, match="speeds = "):
        tune.make_problem("skyhook", None, speeds=())


def test_roads_split_over_speeds_as_evenly_as_possible():
    assert list(tune.road_speeds((15.0, 25.0), 4)) == [15.0, 15.0, 25.0, 25.0]       # multiples: as before
    assert list(tune.road_speeds((15.0, 25.0), 5)) == [15.0, 15.0, 15.0, 25.0, 25.0]
    assert list(tune.road_speeds((10.0, 20.0, 30.0), 4)) == [10.0, 10.0, 20.0, 30.0]  # every speed gets a road
    assert list(tune.road_speeds((20.0,), 3)) == [20.0] * 3


def _recipe(tmp_path, text, name="r.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


BASE = ("[tune]\nname = 'tiny'\nfamily = 'skyhook'\nparameters = ['c_sky', 'vehicle.c1']\nsteps = 1\n"
        "mode = 'reverse'\n[controller]\nc_sky = 3000.0\nideal = false\nu_max = 3000.0\n[roads]\n"
        "speeds = [20.0]\nduration = 1.0\nwarmup = 0.2\nbatch = 4\nvalidation = 4\ncheckpoint_every = 100\n")


@pytest.mark.parametrize("change, match", [
    (("parameters = ['c_sky', 'vehicle.c1']", "parameters = []"), r":4: tune\.parameters: an empty list"),
    (("speeds = [20.0]\nduration = 1.0\nwarmup = 0.2\nbatch = 4", "speeds = [15.0, 25.0]\nduration = 1.0\n"
      "warmup = 0.2\nbatch = 1"), r":15: roads\.batch: 1 roads for 2 speeds; allowed: at least one road per speed"),
    (("speeds = [20.0]", "speeds = []"), r":12: roads\.speeds: an empty list"),
    (("c_sky = 3000.0", "c_sky = 0.0"), r":8: controller\.c_sky: c_sky starts at 0"),
    (("c_sky = 3000.0", "c_sky = -3000.0"), r":8: controller\.c_sky: -3000.0 must be >= 0"),
    (("c_sky = 3000.0", "c_sky = 'abc'"), r":8: controller\.c_sky: expected float, got str"),
    (("u_max = 3000.0", "u_max = -5.0"), r":10: controller\.u_max: -5.0 must be > 0"),
    (("u_max = 3000.0", "u_max = 3000.0\nfoo = 1"), r":11: controller\.foo: unknown key"),
    (("steps = 1", "tune.steps = 1"), r":5: tune\.tune: unknown key"),
    (("duration = 1.0", "duration = 1.0005"), r":13: roads\.duration: 1\.0005 s is not a whole number of steps"),
    (("warmup = 0.2", "warmup = 1.0"), r":14: roads\.warmup: 1 s leaves no sample after the warm-up"),
    (("checkpoint_every = 100\n", "checkpoint_every = 100\n[loss]\ntyre_bound = 1.5\n"),
     r":19: loss\.tyre_bound: 1\.5 is out of range; allowed: 0 < bound < 1"),
    (("family = 'skyhook'\nparameters = ['c_sky', 'vehicle.c1']", "family = 'passive'\nparameters = ['vehicle.c1']"),
     r":8: controller\.c_sky: the passive family has no controller parameters"),
])
def test_recipe_errors_name_key_and_line_before_compiling(tmp_path, change, match):
    path = _recipe(tmp_path, BASE.replace(*change))
    with pytest.raises(ConfigError, match=match):
        tune.controller_from_recipe(tune.load_recipe(path))      # everything checked here is checked
    with pytest.raises(ConfigError, match=match):                # before problem_from_recipe compiles
        tune.problem_from_recipe(tune.load_recipe(path))


def test_recipe_controller_table_overrides_the_default_start(tmp_path):
    # batch 5 over 2 speeds is allowed (split 3 + 2); a table with c_sky alone keeps make_problem's
    # start (ideal form, 3 kN limit), as tuning/README.md says
    text = BASE.replace("ideal = false\nu_max = 3000.0\n", "").replace("c_sky = 3000.0", "c_sky = 2000.0")
    text = text.replace("speeds = [20.0]", "speeds = [15.0, 25.0]").replace("batch = 4", "batch = 5")
    car, c = tune.controller_from_recipe(tune.load_recipe(_recipe(tmp_path, text)))
    d = tune.start_controller("skyhook", car)
    assert (float(c.c_sky), c.ideal, float(c.u_max)) == (2000.0, d.ideal, float(d.u_max)) == (2000.0, True, 3000.0)


def test_public_names_are_exported():
    for name in ("apply", "run_recipe", "initial_raw", "LossWeights", "load_tuned", "start_controller"):
        assert name in tune.__all__ and getattr(tune, name).__doc__


# ------------------------------------------------------------------- checkpoint identity


def stepped(tuner, state, n):
    """``state`` after ``n`` optimiser updates with zero gradients and their history rows: a
    checkpoint whose step agrees with its history and optimiser state, without a rollout."""
    opt_state, raw = state["opt_state"], state["raw"]
    for _ in range(n):
        _, opt_state = tuner.opt.update(jax.tree_util.tree_map(jnp.zeros_like, raw), opt_state, raw)
    return dict(state, step=n, opt_state=opt_state,
                history=[dict(step=i + 1, train=1.0) for i in range(n)])


def test_a_checkpoint_resumes_only_into_the_run_that_wrote_it(tmp_path):
    import dataclasses

    p = fake("skyhook", ("c_sky", "vehicle.c1"))
    tuner = tune.Tuner(p, learning_rate=0.1, mode="reverse")
    state = tuner.init()
    ckpt = str(tmp_path / "checkpoint.npz")
    tune.save_checkpoint(ckpt, stepped(tuner, state, 3))
    assert tune.load_checkpoint(ckpt, tune.Tuner(fake("skyhook", ("c_sky", "vehicle.c1")), learning_rate=0.1,
                                                  mode="reverse").init())["step"] == 3
    c = p.base_controller
    others = [("start controller", dataclasses.replace(p, base_controller=c.replace(c_sky=c.c_sky * 2)), {}),
              ("start controller", dataclasses.replace(p, base_controller=c.replace(u_max=c.u_max / 6)), {}),
              ("start controller", dataclasses.replace(p, base_controller=c.replace(ideal=False)), {}),
              ("warmup: 0.2 there, 0.5 here", dataclasses.replace(p, warmup=0.5), {}),
              ("checkpoint_every: 100 there, 50 here", dataclasses.replace(p, checkpoint_every=50), {}),
              ("truncate: False there, True here", dataclasses.replace(p, truncate=True), {}),
              ("fixed_roads: False there, True here", dataclasses.replace(p, fixed_roads=True), {}),
              ("learning_rate: 0.1 there, 0.5 here", p, dict(learning_rate=0.5)),
              ("clip: 1.0 there, 2.0 here", p, dict(clip=2.0)),
              ("mode: reverse there, auto here", p, dict(mode="auto"))]
    for what, q, kw in others:
        settings = dict(dict(learning_rate=0.1, mode="reverse"), **kw)
        template = tune.Tuner(q, **settings).init()
        with pytest.raises(ValueError, match=r"checkpoint of another tuning run \(.*" + what +
                           r".*use a fresh --out directory, or delete .*checkpoint\.npz to start this run over"):
            tune.load_checkpoint(ckpt, template)
    # tune() refuses it too, before compiling anything; and a run past the steps asked for
    with pytest.raises(ValueError, match="learning_rate: 0.1 there, 0.5 here"):
        tune.tune(p, 5, str(tmp_path), progress=False, learning_rate=0.5, mode="reverse")
    with pytest.raises(tune.TuningError, match=r"is at step 3, past the 2 steps asked for: a run cannot be shortened"):
        tune.tune(p, 2, str(tmp_path), progress=False, learning_rate=0.1, mode="reverse")
    # a checkpoint of the format before (no record of the start and the optimiser) is refused
    tune.save_checkpoint(ckpt, dict(state, identity="skyhook:c_sky,vehicle.c1:C:(20.0,):1.0:0.001:2:2:0:(1.0,)"))
    with pytest.raises(ValueError, match="written by an earlier jaxsusp"):
        tune.load_checkpoint(ckpt, state)


# ------------------------------------------------------------------- the tuned result, reloaded


@pytest.mark.slow
def test_load_tuned_rebuilds_the_tuned_pair_and_its_validation_metrics(tmp_path):
    import json

    path = _recipe(tmp_path, BASE)
    out = tmp_path / "o"
    res = tune.run_recipe(path, str(out), progress=False)
    with open(out / "tuned_parameters.json") as f:
        saved = json.load(f)
    start = saved["start_configuration"]
    assert start["controller"]["class"] == "Skyhook" and start["controller"]["ideal"] is False
    assert start["controller"]["u_max"] == 3000.0 and start["controller_table"]["c_sky"] == 3000.0
    assert start["vehicle"]["c1"] == 1600.0 and start["parameters"] == ["c_sky", "vehicle.c1"]
    vehicle, controller = tune.load_tuned(out)
    for a, b in ((vehicle, res["vehicle"]), (controller, res["controller"])):
        assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # the loaded pair, simulated on the held-out roads, gives the recorded validation metrics
    problem, _ = tune.problem_from_recipe(tune.load_recipe(path))
    tuner = tune.Tuner(problem)
    m = tune.evaluate(problem, vehicle, controller, tuner.val_stream)
    for k in ("heave_acc_wk_rms", "tyre_load_ratio", "susp_defl_peak", "force_rms"):
        np.testing.assert_allclose(float(np.mean(np.asarray(m[k]))), saved["validation_after"][k], rtol=1e-9, err_msg=k)
    np.testing.assert_allclose(float(tune.loss_from_metrics(problem, m, tuner.val_scale)),
                               saved["validation_after"]["loss"], rtol=1e-9)


def test_recipe_vehicle_table_sets_the_plant_and_the_design_car(tmp_path):
    import jaxsusp as js
    text = BASE.replace("family = 'skyhook'\nparameters = ['c_sky', 'vehicle.c1']", "family = 'lqr'\nparameters = ['w_force']")
    text = text.replace("[controller]\nc_sky = 3000.0\nideal = false\nu_max = 3000.0\n", "")
    car, c = tune.controller_from_recipe(tune.load_recipe(_recipe(tmp_path, text + "[vehicle]\nm = 1800.0\n"
                                                                  "tyre_liftoff = true\n")))
    assert float(car.m) == 1800.0 and car.tyre_liftoff and float(car.ks) == float(js.VehicleParams.paper().ks)
    assert float(c.model.m) == 1800.0                      # LQR designed on the loaded car
    paper_car, paper_c = tune.controller_from_recipe(tune.load_recipe(_recipe(tmp_path, text)))
    assert not paper_car.tyre_liftoff and float(paper_c.model.m) == float(js.VehicleParams.paper().m)
    # a different car is a different run: a checkpoint of one is refused by the other
    problem = lambda v, ctl: tune.TuningProblem(family="lqr", names=("force",), base_vehicle=v,  # noqa: E731
                                                base_controller=ctl, weights=tune.LossWeights())
    ids = [tune.run_identity(problem(v, ctl), {})["start"] for v, ctl in
           ((car, c), (paper_car, paper_c), (car.replace(tyre_liftoff=False), c))]
    assert len(set(ids)) == 3


@pytest.mark.parametrize("table, match", [
    ("[vehicle]\nm = -5.0\n", r":19: vehicle\.m: -5\.0 must be > 0"),
    ("[vehicle]\nmass = 1800.0\n", r":19: vehicle\.mass: unknown key"),
    ("[vehicle]\nm = [1500.0, 1800.0]\n", r":19: vehicle\.m: expected float, got list"),
    ("[vehicle]\nkt = 1e9\n", r":11: roads\.dt: dt = 0\.001 s is too coarse .* for the car of the \[vehicle\] table"),
])
def test_recipe_vehicle_errors_name_key_and_line(tmp_path, table, match):
    with pytest.raises(ConfigError, match=match):
        tune.controller_from_recipe(tune.load_recipe(_recipe(tmp_path, BASE + table)))


def test_pareto_points_are_tuned_on_the_recipes_vehicle_and_rows_of_another_car_are_not_reused(tmp_path, monkeypatch):
    from jaxsusp import pareto

    seen = []

    def fake_tune(problem, n_steps, point_dir, **kw):      # the car, not the optimisation, is tested here
        seen.append(problem.base_vehicle)
        after = {k: 1.0 for k in ("heave_acc_wk_rms", "pitch_acc_we_rms", "roll_acc_we_rms", "tyre_load_ratio",
                                  "susp_defl_peak", "force_rms", "force_rate_rms", "loss")}
        return dict(after=after, mode="reverse")

    monkeypatch.setattr(pareto, "tune", fake_tune)
    text = ("[tune]\nfamily = 'skyhook'\nparameters = ['c_sky']\nsteps = 1\n[roads]\nspeeds = [20.0]\n"
            "duration = 1.0\nwarmup = 0.2\nbatch = 2\nvalidation = 2\n")
    recipe = tmp_path / "r.toml"
    recipe.write_text(text)
    out = str(tmp_path / "o")
    pareto.pareto_front(tune.load_recipe(str(recipe)), (0.3,), ("passive",), out_dir=out, progress=False)
    row = os.path.join(out, "points", "passive_tyre0.3", "row.json")
    os.makedirs(os.path.dirname(row), exist_ok=True)
    with open(row, "w") as f:       # as the finished point would have written it
        json.dump(dict(identity=pareto._point_identity(tune.load_recipe(str(recipe)), "passive", 0.3, 1,
                                                       tune._digest((seen[0], tune.start_controller("passive")))),
                       row={"family": "passive"}), f)
    recipe.write_text(text + "[vehicle]\nm = 1800.0\n")
    pareto.pareto_front(tune.load_recipe(str(recipe)), (0.3,), ("passive",), out_dir=out, progress=False)
    assert [float(v.m) for v in seen] == [float(seen[0].m), 1800.0]     # retuned on the heavier car


def test_force_rate_penalty_is_off_by_default_and_smooth_above_its_bound():
    p = tune.TuningProblem(family="lqr", names=("w_force",), base_vehicle=None, base_controller=None,
                           weights=tune.LossWeights())
    m = {k: jnp.asarray([1.0]) for k in ("heave_acc_wk_rms", "pitch_acc_we_rms", "roll_acc_we_rms")}
    m.update(travel_excess_rms=jnp.zeros(1), tyre_load_ratio=jnp.asarray([0.2]), force_excess_rms=jnp.zeros(1))
    scale = {a: jnp.ones(1) for a in ("heave", "pitch", "roll")}
    loss = lambda w, rate: float(tune.loss_from_metrics(dataclasses.replace(p, weights=w), dict(  # noqa: E731
        m, force_rate_rms=jnp.asarray([rate])), scale))
    base = loss(tune.LossWeights(), 0.0)
    assert loss(tune.LossWeights(), 1e7) == base                    # weight 0: no term
    on = tune.LossWeights(force_rate=1.0, force_rate_limit=1e5)
    assert loss(on, 5e4) - base < 1e-6                               # inside the bound: ~0
    assert loss(on, 2e5) - base == pytest.approx(100.0, rel=1e-3)    # 100 % over: 1e2 (excess / bound)^2
    with pytest.raises(ValueError, match="LossWeights.force_rate_limit"):
        tune.check_weights(tune.LossWeights(force_rate_limit=0.0))


def test_before_after_shows_the_smoothing_floor_as_zero_without_a_ratio():
    before = dict(loss=2.39, heave_acc_wk_rms=0.5992, pitch_acc_we_rms=0.1, roll_acc_we_rms=0.2, heave_acc_rms=0.64,
                  pitch_acc_rms=0.76, roll_acc_rms=1.7, susp_defl_peak=0.035, tyre_load_ratio=0.26, force_rms=0.0,
                  force_rate_rms=0.0, travel_excess_rms=1e-15)                       # sqrt(0 + 1e-30): no excess at all
    after = dict(before, loss=1.821, force_rms=166.7, travel_excess_rms=1.0000000000000002e-15)
    rows = {r["metric"]: r for r in tune.before_after_rows(before, after, travel_limit=0.08)}
    assert list(rows) == list(tune.BEFORE_AFTER_METRICS)
    assert rows["travel_excess_rms"] == dict(metric="travel_excess_rms", before=0.0, after=0.0, ratio=None)
    assert rows["force_rms"]["ratio"] is None and rows["loss"]["ratio"] == pytest.approx(1.821 / 2.39)
    # a real excess stays
    real = tune.before_after_rows(before, dict(after, travel_excess_rms=2e-3), travel_limit=0.08)[-1]
    assert real["after"] == 2e-3 and real["before"] == 0.0 and real["ratio"] is None
    md = tune.before_after_markdown(list(rows.values()))
    assert "| travel_excess_rms | 0 | 0 | - |" in md and "1e-15" not in md
    assert md.splitlines()[1] == "| --- | ---: | ---: | ---: |"           # '-' keeps the column numeric


# ------------------------------------------------------------- robust tuning: plant variants


def test_roads_split_over_speeds_and_plant_variants_in_equal_blocks():
    p = fake("skyhook", ("c_sky",), speeds=(15.0, 25.0), batch=8, n_val=8,
             variants=(("m", (1400.0, 1800.0)), ("actuator_tau", (0.0, 0.01))))
    assert tune.variant_cells(p) == [dict(m=1400.0, actuator_tau=0.0), dict(m=1400.0, actuator_tau=0.01),
                                     dict(m=1800.0, actuator_tau=0.0), dict(m=1800.0, actuator_tau=0.01)]
    speeds, variant = tune.road_cells(p, 16)
    assert list(speeds) == [15.0] * 8 + [25.0] * 8 and list(variant) == [0, 0, 1, 1, 2, 2, 3, 3] * 2
    car = tune.plant(p, p.base_vehicle, 16)
    assert list(np.asarray(car.m)) == [1400.0] * 4 + [1800.0] * 4 + [1400.0] * 4 + [1800.0] * 4
    assert list(np.asarray(car.actuator_tau)) == [0.0, 0.0, 0.01, 0.01] * 4
    assert float(car.ks) == float(p.base_vehicle.ks)                    # the other leaves stay the car's
    q = fake("skyhook", ("c_sky",), speeds=(15.0, 25.0))                 # no variants: road_speeds, the car itself
    assert tune.variant_cells(q) == [{}] and list(tune.road_cells(q, 5)[0]) == list(tune.road_speeds((15.0, 25.0), 5))
    assert tune.plant(q, q.base_vehicle, 5) is q.base_vehicle


def test_each_road_is_driven_by_its_variant_and_normalised_by_that_variants_passive_car():
    import jaxsusp as js
    p = small("skyhook", ("c_sky",), duration=2.0, warmup=0.5, batch=4, n_val=4, speeds=(20.0,),
              variants=(("m", (1300.0, 1900.0)),))
    ref = p.reference["heave"][20.0]
    assert len(ref) == 2 and ref[0] > ref[1] * 1.05          # the lighter body rides rougher (passive)
    stream, scale = tune._roads(p, jax.random.PRNGKey(5), 4)
    np.testing.assert_array_equal(np.asarray(scale["heave"]), [ref[0], ref[0], ref[1], ref[1]])
    m = tune.evaluate(p, p.base_vehicle, p.base_controller, stream)
    for j, mass in enumerate((1300.0, 1900.0)):     # each half of the batch alone, on its own car
        half = jax.tree_util.tree_map(lambda a: a[..., 2 * j:2 * j + 2] if jnp.ndim(a) else a, stream)  # cars last
        alone = js.simulate_metrics(p.base_vehicle.replace(m=jnp.asarray(mass)), p.base_controller, half, p.dt,
                                    warmup=p.warmup, bands=(), checkpoint_every=p.checkpoint_every,
                                    travel_limit=p.weights.travel_limit, force_limit=p.weights.force_limit)
        for k in ("heave_acc_wk_rms", "tyre_load_ratio", "susp_defl_peak"):
            np.testing.assert_allclose(np.asarray(m[k])[2 * j:2 * j + 2], np.asarray(alone[k]), rtol=1e-12, err_msg=k)
    # the controller keeps its design car: Skyhook's model is the nominal car's, whatever the plant
    assert float(tune.apply(p, tune.initial_raw(p))[1].model.m) == float(p.base_vehicle.m)
    # one variant at the car's own value is the problem without variants (loss and gradient)
    one = small("skyhook", ("c_sky",), duration=2.0, warmup=0.5, batch=4, n_val=4, speeds=(20.0,),
                variants=(("m", (float(p.base_vehicle.m),)),))
    none = small("skyhook", ("c_sky",), duration=2.0, warmup=0.5, batch=4, n_val=4, speeds=(20.0,))
    np.testing.assert_allclose(one.reference["heave"][20.0][0], none.reference["heave"][20.0], rtol=1e-12)
    raw, key5 = {"c_sky": jnp.asarray(0.3)}, jax.random.PRNGKey(5)
    (l1, g1), (l0, g0) = (jax.jit(lambda r, s, c, q=q: tune.gradient(q, r, s, c))(raw, *tune._roads(q, key5, 4))
                          for q in (one, none))
    np.testing.assert_allclose(float(l1), float(l0), rtol=1e-12)
    np.testing.assert_allclose(float(g1["c_sky"]), float(g0["c_sky"]), rtol=1e-10)
    # the per-variant validation report: each variant's loss and comfort ratio on its own roads
    rows = tune.Tuner(p).validation_by_variant(tune.initial_raw(p))
    assert [r["m"] for r in rows] == [1300.0, 1900.0]
    loss, _ = tune.Tuner(p).validation(tune.initial_raw(p))
    np.testing.assert_allclose(np.mean([r["loss"] for r in rows]), loss, rtol=1e-12)   # equal shares
    assert all(0.2 < r["heave_ratio"] < 1.5 for r in rows)


@pytest.mark.parametrize("variants, kw, match", [
    ((("mass", (1.0,)),), {}, r"variants: 'mass' is not a VehicleParams leaf; allowed: m, mu"),
    ((("m", (1400.0, 1400.0)),), {}, r"variants: m: 1400\.0 is given twice"),
    ((("m", ()),), {}, r"variants: m has no values"),
    ((("m", (1400.0,)), ("m", (1500.0,))), {}, r"variants: 'm' is given twice; allowed: each field once"),
    ((("c1", (1000.0, 1200.0)),), dict(names=("c_sky", "vehicle.c1")), r"variants: 'c1' is also tuned"),
    ((("m", (1400.0, 1800.0)),), dict(batch=3), r"batch = 3 must be >= 4, the number of speeds x plant variants"),
    ((("m", (1400.0, -5.0)),), {}, r"variants: the plant \{'m': -5\.0\}: VehicleParams\.m = -5"),
])
def test_plant_variants_are_checked_before_compiling(variants, kw, match):
    names = kw.pop("names", ("c_sky",))
    with pytest.raises(ValueError, match=match):
        tune.make_problem("skyhook", names, speeds=(15.0, 25.0), batch=kw.pop("batch", 4), n_val=4,
                          variants=variants, **kw)


def test_recipe_variants_table_sets_the_problem_and_its_identity(tmp_path):
    text = BASE + "[variants]\nm = [1400.0, 1800.0]\nactuator_tau = 0.01\n"
    recipe = tune.load_recipe(_recipe(tmp_path, text))
    assert recipe["variants"] == dict(m=[1400.0, 1800.0], actuator_tau=[0.01])
    car, c = tune.controller_from_recipe(recipe)
    assert car.actuator_tau is None and float(car.m) == float(tune.VehicleParams.paper().m)   # the design car
    p = fake("skyhook", ("c_sky", "vehicle.c1"), variants=(("m", (1400.0, 1800.0)),), batch=2, n_val=2)
    assert tune.run_identity(p, {})["variants"] == [["m", [1400.0, 1800.0]]]
    assert "variants" not in tune.run_identity(fake("skyhook", ("c_sky", "vehicle.c1")), {})   # as before
    for table, match in (("[variants]\nm = [1400.0, 1400.0]\n", r":19: variants\.m: 1400\.0 is given twice"),
                         ("[variants]\ntyre_liftoff = [true, false]\n", r":19: variants\.tyre_liftoff: unknown key"),
                         ("[variants]\nc1 = [1000.0, 1200.0]\n", r":19: variants\.c1: vehicle\.c1 is tuned"),
                         ("[variants]\nm = [1400.0, 1800.0]\nmu = [40.0, 50.0, 60.0]\n",
                          r":15: roads\.batch: 4 roads for 1 speeds x 6 plant variants; allowed: at least one road "
                          r"per speed and variant \(>= 6\)"),
                         ("[variants]\nm = [1400.0, -5.0]\n", r":19: variants\.m: -5\.0 must be > 0")):
        with pytest.raises(ConfigError, match=match):
            tune.load_recipe(_recipe(tmp_path, BASE + table))
    with pytest.raises(ConfigError, match=r":18: variants: the plant \{'m': 1400\.0, 'kt': 1000000000\.0\}: dt = 0\.001 s is "
                                          r"too coarse"):
        tune.problem_from_recipe(tune.load_recipe(_recipe(tmp_path, BASE + "[variants]\nm = 1400.0\nkt = 1e9\n")))


@pytest.mark.slow
def test_a_robust_run_reports_each_variant_and_robustness_py_evaluates_it_again(tmp_path):
    import csv
    import importlib.util

    text = ("[tune]\nname = 'tiny'\nfamily = 'skyhook'\nparameters = ['c_sky']\nsteps = 1\nlearning_rate = 0.2\n"
            "eval_every = 1\nmode = 'reverse'\n[roads]\nspeeds = [20.0]\nduration = 1.6\nwarmup = 0.5\nbatch = 4\n"
            "validation = 4\n[variants]\nm = [1300.0, 1900.0]\n")
    out = tmp_path / "o"
    res = tune.run_recipe(_recipe(tmp_path, text), str(out), progress=False)
    with open(out / "variants.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["m"]) for r in rows] == [1300.0, 1900.0]
    assert {"loss_before", "loss_after", "heave_ratio_after", "tyre_load_ratio_before"} <= set(rows[0])
    # equal shares of the validation roads: the run's validation loss is the mean of the variants'
    np.testing.assert_allclose(np.mean([float(r["loss_after"]) for r in rows]), res["after"]["loss"], rtol=1e-9)
    assert "| m |" in (out / "variants.md").read_text()
    # the evaluation script, on the run's own variants and validation roads, gives the run's own report
    spec = importlib.util.spec_from_file_location("robustness", os.path.join(ROOT, "tuning", "robustness.py"))
    robustness = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(robustness)
    again = robustness.evaluate_run(str(out), (("m", (1300.0, 1900.0)),), 4, seed=0)
    for mine, theirs in zip(res["after_by_variant"], again):
        for k in ("loss", "heave_ratio", "pitch_ratio", "tyre_load_ratio", "susp_defl_peak"):
            np.testing.assert_allclose(theirs[k], mine[k], rtol=1e-9, err_msg=k)
