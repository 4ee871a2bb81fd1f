"""Tuning recipes: loaded, and every error named with its key and line before anything is compiled."""

import glob
import os

import pytest

from jaxsusp import limits, tune
from jaxsusp.config import ConfigError
from jaxsusp.controllers import make
from jaxsusp.params import VehicleParams
from tuning_helpers import ROOT, BASE, RECIPE, fake, fake_skyhook, write_recipe as _recipe
from errors import raises_naming


@pytest.mark.slow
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
    with raises_naming(ConfigError, "bad.toml:3", "tune.parameters", "'Q'", "skyhook"):
        tune.load_recipe(str(bad))
    bad.write_text("[tune]\nfamily = 'skyhook'\nparameters = ['c_sky']\n[roads]\nspeeds = [20.0]\nbatchsize = 3\n")
    with raises_naming(ConfigError, "bad.toml:6", "roads.batchsize"):
        tune.load_recipe(str(bad))


@pytest.mark.parametrize("change, names", [
    (("parameters = ['c_sky', 'vehicle.c1']", "parameters = []"), ("r.toml:4", "tune.parameters")),
    (("speeds = [20.0]\nduration = 1.0\nwarmup = 0.2\nbatch = 4", "speeds = [15.0, 25.0]\nduration = 1.0\n"
      "warmup = 0.2\nbatch = 1"), ("r.toml:15", "roads.batch", "1")),
    (("speeds = [20.0]", "speeds = []"), ("r.toml:12", "roads.speeds")),
    (("c_sky = 3000.0", "c_sky = 0.0"), ("r.toml:8", "controller.c_sky", "0")),
    (("c_sky = 3000.0", "c_sky = -3000.0"), ("r.toml:8", "controller.c_sky", "-3000.0")),
    (("c_sky = 3000.0", "c_sky = 'abc'"), ("r.toml:8", "controller.c_sky", "'abc'")),
    (("u_max = 3000.0", "u_max = -5.0"), ("r.toml:10", "controller.u_max", "-5.0")),
    (("u_max = 3000.0", "u_max = 3000.0\nfoo = 1"), ("r.toml:11", "controller.foo")),
    (("steps = 1", "tune.steps = 1"), ("r.toml:5", "tune.tune")),
    (("duration = 1.0", "duration = 1.0005"), ("r.toml:13", "roads.duration", "1.0005")),
    (("warmup = 0.2", "warmup = 1.0"), ("r.toml:14", "roads.warmup")),
    (("checkpoint_every = 100\n", "checkpoint_every = 100\n[loss]\ntyre_bound = 1.5\n"),
     ("r.toml:19", "loss.tyre_bound", "1.5")),
    (("family = 'skyhook'\nparameters = ['c_sky', 'vehicle.c1']", "family = 'passive'\nparameters = ['vehicle.c1']"),
     ("r.toml:8", "controller.c_sky", "passive")),
])
def test_recipe_errors_name_key_and_line_before_compiling(tmp_path, change, names):
    path = _recipe(tmp_path, BASE.replace(*change))
    with raises_naming(ConfigError, *names):
        tune.controller_from_recipe(tune.load_recipe(path))      # everything checked here is checked
    with raises_naming(ConfigError, *names):                     # before problem_from_recipe compiles
        tune.problem_from_recipe(tune.load_recipe(path))


def test_recipe_controller_table_overrides_the_default_start(tmp_path):
    # batch 5 over 2 speeds is allowed (split 3 + 2); a table with c_sky alone takes make's other
    # defaults (the add-on form, unlimited, the plant as its model), as every job does
    text = BASE.replace("ideal = false\nu_max = 3000.0\n", "").replace("c_sky = 3000.0", "c_sky = 2000.0")
    text = text.replace("speeds = [20.0]", "speeds = [15.0, 25.0]").replace("batch = 4", "batch = 5")
    car, c = tune.controller_from_recipe(tune.load_recipe(_recipe(tmp_path, text)))
    d = make("skyhook", car)
    assert (float(c.c_sky), c.ideal, c.u_max) == (2000.0, d.ideal, d.u_max) == (2000.0, False, None)
    assert c.model is car


def test_recipe_kind_is_family_and_may_be_an_import_path(tmp_path):
    plain = tune.load_recipe(_recipe(tmp_path, BASE))
    kind = tune.load_recipe(_recipe(tmp_path, BASE.replace("family = 'skyhook'", "kind = 'skyhook'"), "k.toml"))
    assert plain["tune"]["kind"] == plain["tune"]["family"] == kind["tune"]["kind"] == kind["tune"]["family"] == "skyhook"
    assert plain["kind_key"] == "family" and kind["kind_key"] == "kind"
    for change, match in ((("family = 'skyhook'", "family = 'skyhook'\nkind = 'lqr'"),
                           r":3: tune\.family: 'skyhook' differs from kind = 'lqr'"),
                          (("family = 'skyhook'\n", ""), r"tune: missing required key 'kind'"),
                          (("family = 'skyhook'", "kind = 'sky'"),
                           r":3: tune\.kind: 'sky'; allowed: passive, skyhook, lqr, psmc, preview_lqr, policy, or an import path"),
                          (("family = 'skyhook'", "kind = 'no_such_module:f'"),
                           r":3: tune\.kind: kind = 'no_such_module:f': no module 'no_such_module' in .* or on sys\.path")):
        with pytest.raises(ConfigError, match=match):
            tune.load_recipe(_recipe(tmp_path, BASE.replace(*change), "bad.toml"))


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


@pytest.mark.parametrize("table, names", [
    ("[vehicle]\nm = -5.0\n", ("r.toml:19", "vehicle.m", "-5.0")),
    ("[vehicle]\nmass = 1800.0\n", ("r.toml:19", "vehicle.mass")),
    ("[vehicle]\nm = [1500.0, 1800.0]\n", ("r.toml:19", "vehicle.m", "list")),
    ("[vehicle]\nkt = 1e9\n", ("r.toml:11", "roads.dt", "0.001", "[vehicle]")),
])
def test_recipe_vehicle_errors_name_key_and_line(tmp_path, table, names):
    with raises_naming(ConfigError, *names):
        tune.controller_from_recipe(tune.load_recipe(_recipe(tmp_path, BASE + table)))


def test_recipe_variants_table_sets_the_problem_and_its_identity(tmp_path):
    text = BASE + "[variants]\nm = [1400.0, 1800.0]\nactuator_tau = 0.01\n"
    recipe = tune.load_recipe(_recipe(tmp_path, text))
    assert recipe["variants"] == dict(m=[1400.0, 1800.0], actuator_tau=[0.01])
    car, c = tune.controller_from_recipe(recipe)
    assert car.actuator_tau is None and float(car.m) == float(VehicleParams.paper().m)   # the design car
    p = fake("skyhook", ("c_sky", "vehicle.c1"), variants=(("m", (1400.0, 1800.0)),), batch=2, n_val=2)
    assert tune.run_identity(p, {})["variants"] == [["m", [1400.0, 1800.0]]]
    assert "variants" not in tune.run_identity(fake("skyhook", ("c_sky", "vehicle.c1")), {})   # as before
    for table, names in (("[variants]\nm = [1400.0, 1400.0]\n", ("r.toml:19", "variants.m", "1400.0")),
                         ("[variants]\ntyre_liftoff = [true, false]\n", ("r.toml:19", "variants.tyre_liftoff")),
                         ("[variants]\nc1 = [1000.0, 1200.0]\n", ("r.toml:19", "variants.c1", "vehicle.c1")),
                         ("[variants]\nm = [1400.0, 1800.0]\nmu = [40.0, 50.0, 60.0]\n",
                          ("r.toml:15", "roads.batch", "4", "6")),        # the bound: speeds x variants
                         ("[variants]\nm = [1400.0, -5.0]\n", ("r.toml:19", "variants.m", "-5.0"))):
        with raises_naming(ConfigError, *names):
            tune.load_recipe(_recipe(tmp_path, BASE + table))
    with raises_naming(ConfigError, "r.toml:18", "variants", "{'m': 1400.0, 'kt': 1000000000.0}", "dt"):
        tune.problem_from_recipe(tune.load_recipe(_recipe(tmp_path, BASE + "[variants]\nm = 1400.0\nkt = 1e9\n")))


@pytest.mark.parametrize("change, key", [
    (("batch = 2", "batch = 1000000000"), "roads.batch"),
    (("validation = 2", "validation = 1000000000"), "roads.validation"),
    (("duration = 0.5", "dt = 1e-7\nduration = 0.5"), "roads.dt"),
    (("speeds = [20.0]", "speeds = [20.0, 0.05]"), "roads.speeds"),
    (("speeds = [20.0]", "speeds = [150.0]"), "roads.speeds"),
])
def test_recipe_sizes_beyond_the_limits_are_refused_naming_the_key(tmp_path, change, key):
    path = _recipe(tmp_path, RECIPE.replace(*change))
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        tune.problem_from_recipe(tune.load_recipe(path))


def test_a_recipe_run_beyond_the_work_limit_needs_allow_long(tmp_path):
    recipe = tune.load_recipe(_recipe(tmp_path, RECIPE.replace("steps = 2", "steps = 1000000000")))
    with pytest.raises(ConfigError, match=r"tune\.steps"):
        tune.check_recipe_length(recipe)
    tune.check_recipe_length(recipe, allow_long=True)
    with pytest.raises(ConfigError, match=r"tune\.steps"):
        tune.run_recipe(recipe["path"], str(tmp_path / "o"), progress=False)
    assert not os.path.exists(tmp_path / "o")       # refused before the folder was made
    with pytest.raises(limits.LimitError, match="steps"):
        tune.tune(fake_skyhook(), 10 ** 9, None, progress=False)
