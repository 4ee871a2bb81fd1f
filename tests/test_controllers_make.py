"""One name-to-controller factory, jaxsusp.controllers.make: each kind, the documented defaults, errors naming
the parameter, users' factories by import path (from sys.path and from a folder), and every job using it."""

import argparse
import ast
import inspect
import os
import re
import shutil
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import tune
from jaxsusp.config import ConfigError
from jaxsusp.controllers import fuzzy, make
from jaxsusp.controllers.psmc import DEFAULT_SPANS
from jaxsusp.tuning.checkpoint import digest
from tuning_helpers import ROOT

HERE = os.path.dirname(os.path.abspath(__file__))
CAR = js.VehicleParams.paper().replace(m=jnp.asarray(1700.0))      # a plant that is not the article's car


def _documented_defaults() -> dict:
    """``{(kind, option): default cell}`` of the one defaults table of docs/controllers.md."""
    text = open(os.path.join(ROOT, "docs", "controllers.md"), encoding="utf-8").read()
    section = text.split("\n## Defaults\n", 1)[1].split("\n## ", 1)[0]
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in section.splitlines()
            if line.startswith("| `")]
    return {(kind.strip("`"), option.strip("`")): default for kind, option, default, _ in rows}


def _option_value(kind: str, ctrl, option: str):
    """The value an option of ``kind`` gave the built controller."""
    if kind == "preview_lqr" and option in ("lookahead", "wheelbase", "noise"):
        return getattr(ctrl.preview, option)
    if kind == "policy" and option in ("lookahead", "wheelbase", "noise", "speed", "dt", "preview_spacing"):
        # the default policy has no preview and keeps none of these: the factory's defaults
        return inspect.signature(js.controllers.policy).parameters[option].default
    if kind in ("lqr", "preview_lqr"):
        lqr_fields = {"heave": ("w_acc", 0), "pitch": ("w_acc", 1), "roll": ("w_acc", 2), "susp_defl": ("w_defl",),
                      "tyre_defl": ("w_tyre",), "force": ("w_force",)}
        field, *index = lqr_fields.get(option, (option,))
        value = getattr(ctrl, field)
        return value[index[0]] if index else value
    return getattr(ctrl, option)


def test_the_documented_defaults_are_make_s():
    table = _documented_defaults()
    for kind in ("skyhook", "lqr", "psmc", "preview_lqr", "policy"):     # every option of every built-in is in the table, once
        options = {o for k, o in table if k == kind}
        fn = getattr(js.controllers, kind)
        signature = [p.name for p in inspect.signature(fn).parameters.values()][1 if kind in ("lqr", "preview_lqr", "policy") else 0:]
        expected = set(signature) if kind != "psmc" else (
            {f for f in js.controllers.PSMC.__dataclass_fields__ if f not in ("gain", "attitude")} | {"model_actuator_tau"})
        expected -= {"overrides"}
        assert options == expected, kind
    assert ("passive", "(none)") in table
    built = {k: make(k, CAR) for k in ("skyhook", "lqr", "psmc", "preview_lqr", "policy")}
    derived = {("skyhook", "model"), ("lqr", "model_actuator_tau"), ("psmc", "Q"), ("psmc", "R"), ("psmc", "centres"),
               ("psmc", "widths"), ("psmc", "model"), ("psmc", "model_actuator_tau"),
               ("preview_lqr", "model_actuator_tau"), ("policy", "key"), ("policy", "output_scale")}
    for (kind, option), cell in table.items():
        if kind == "passive" or (kind, option) in derived:
            continue
        literal = re.match(r"`([^`]*)`", cell)
        assert literal, (kind, option, cell)
        want = ast.literal_eval(literal.group(1))
        got = _option_value(kind, built[kind], option)
        if want is None or isinstance(want, (bool, str)):
            assert type(got) is type(want) and got == want, (kind, option)
        else:
            np.testing.assert_allclose(np.asarray(got), np.asarray(want, float), rtol=1e-12, err_msg=f"{kind}.{option}")
    # the derived defaults: the plant, its linear model with its own lag, the article's weights and memberships
    sky, lqr, psmc = built["skyhook"], built["lqr"], built["psmc"]
    assert table[("skyhook", "model")] == "`car`" and sky.model is CAR
    assert table[("psmc", "model")] == "`car.linear()`" and digest(psmc.model) == digest(CAR.linear())
    assert digest(lqr.model) == digest(CAR.linear()) and table[("lqr", "model_actuator_tau")].startswith('`"car"`')
    np.testing.assert_allclose(psmc.Q, [CAR.m ** 2, CAR.Jy ** 2, CAR.Jx ** 2])
    np.testing.assert_allclose(psmc.R, 1e-3 * 0.02 ** 2 * np.ones(4))
    centres, widths = fuzzy.default_centres(DEFAULT_SPANS)
    np.testing.assert_allclose(psmc.centres, centres)
    np.testing.assert_allclose(psmc.widths, widths)
    # the policy's key and output scale are its initial weights
    np.testing.assert_array_equal(built["policy"].weights, js.controllers.policy(
        CAR, key=jax.random.PRNGKey(0), output_scale=0.01).weights)
    assert built["policy"].model is CAR


def test_each_built_in_kind_is_its_factory_built_for_the_car():
    assert isinstance(make("passive", CAR), js.controllers.Passive)
    sky = make("skyhook", CAR, c_sky=2500.0, ideal=True, u_max=3000.0)
    assert digest(sky) == digest(js.controllers.skyhook(2500.0, ideal=True, u_max=3000.0, model=CAR))
    assert digest(make("lqr", CAR, force=2.0)) == digest(js.controllers.lqr(CAR, force=2.0))
    assert digest(make("psmc", CAR, groundhook=200.0)) == digest(js.controllers.psmc(CAR, groundhook=200.0))
    assert make("skyhook", None).model.m == js.VehicleParams.paper().m        # no car: the article's


@pytest.mark.parametrize("call, error, match", [
    (lambda: make("skyhok", CAR), ValueError,
     r"kind = 'skyhok'; allowed: 'passive', 'skyhook', 'lqr', 'psmc', 'preview_lqr', 'policy', or an import path "
     r"'package\.module:factory'"),
    (lambda: make(3, CAR), TypeError, r"kind = 3 must be a string"),
    (lambda: make("passive", CAR, c_sky=1.0), ValueError, r"passive option 'c_sky' is unknown; allowed: none"),
    (lambda: make("skyhook", CAR, gain=1.0), ValueError,
     r"skyhook option 'gain' is unknown; allowed: c_sky, ideal, u_max, model"),
    (lambda: make("lqr", CAR, model=CAR), ValueError, r"lqr option 'model' is unknown; allowed: heave, pitch"),
    (lambda: make("psmc", CAR, gain=1.0), ValueError, r"psmc\(\) got unknown parameters \['gain'\]; allowed:"),
    (lambda: make("skyhook", "paper"), TypeError, r"make\('skyhook'\) car = 'paper' must be a jaxsusp\.VehicleParams"),
    (lambda: make("no_such_module:f", CAR), ValueError, r"kind = 'no_such_module:f': no module 'no_such_module' on sys\.path"),
    (lambda: make("user_controllers:nothing", CAR), ValueError,
     r"kind = 'user_controllers:nothing': 'user_controllers' \(.*user_controllers\.py\) has no attribute 'nothing'"),
    (lambda: make("user_controllers:hybrid", CAR, c_gnd=1.0, gain=2.0), TypeError, r"unexpected keyword argument 'gain'"),
    (lambda: make("user_controllers:not_a_controller", CAR), TypeError,
     r"the factory returned a dict, not a jaxsusp\.controllers\.Controller"),
])
def test_errors_name_the_parameter_and_the_allowed_values(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_an_import_path_from_sys_path_and_one_relative_to_a_folder(tmp_path):
    import user_controllers                                    # tests/ is on sys.path (conftest)

    ctrl = make("user_controllers:hybrid", CAR, c_sky=[1000.0, 2000.0, 3000.0, 4000.0], c_gnd=300.0)
    assert type(ctrl) is user_controllers.Hybrid and ctrl.model is CAR
    assert ctrl.c_sky.shape == ctrl.c_gnd.shape == (4,) and float(ctrl.c_gnd[3]) == 300.0
    # a module of the same name in a folder: found there first, under a name of its own, once per file
    folder = tmp_path / "recipes"
    folder.mkdir()
    text = open(os.path.join(HERE, "user_controllers.py"), encoding="utf-8").read()
    (folder / "user_controllers.py").write_text(text.replace("c_gnd=500.0", "c_gnd=700.0"))
    local = make("user_controllers:hybrid", CAR, base_dir=str(folder))
    assert float(local.c_gnd[0]) == 700.0 and os.path.samefile(inspect.getfile(type(local)), folder / "user_controllers.py")
    assert type(make("user_controllers:hybrid", CAR, base_dir=folder)) is type(local)   # the same class again
    # ... and nothing global changed: the plain name is still the sys.path module, for a later import too
    assert sys.modules["user_controllers"] is user_controllers
    assert float(make("user_controllers:hybrid", CAR).c_gnd[0]) == 500.0
    assert type(make("user_controllers:hybrid", CAR, base_dir=tmp_path)) is user_controllers.Hybrid  # not there
    # a dotted module is a sub-folder
    (folder / "pkg").mkdir()
    shutil.copy(folder / "user_controllers.py", folder / "pkg" / "mine.py")
    assert float(make("pkg.mine:hybrid", CAR, base_dir=folder).c_gnd[0]) == 700.0
    with pytest.raises(ValueError, match=r"no module 'pkg\.other' in .*recipes or on sys\.path"):
        make("pkg.other:hybrid", CAR, base_dir=folder)


def _args(controller, **kw):
    return argparse.Namespace(**dict(dict(controller=controller, c_sky=None, u_max=None, speed=20.0), **kw))


def test_the_command_line_choices_are_make_s():
    from jaxsusp import cli

    assert cli.CONTROLLERS == ("passive", "skyhook", "skyhook-ideal", "psmc", "lqr", "preview_lqr", "policy")
    # the previewing ones for the road's speed and the control period
    preview = cli._controller(_args("preview_lqr", lookahead=2.0, speed=25.0, dt=5e-4, control_dt=1e-3), CAR)
    assert digest(preview) == digest(make("preview_lqr", CAR, lookahead=2.0, speed=25.0, dt=1e-3))
    assert digest(cli._controller(_args("policy", lookahead=None, dt=1e-3, control_dt=None), CAR)) == \
        digest(make("policy", CAR))
    assert digest(cli._controller(_args("policy", lookahead=5.0, speed=25.0, dt=1e-3, control_dt=None), CAR)) == \
        digest(make("policy", CAR, lookahead=5.0, speed=25.0, dt=1e-3))
    ideal = cli._controller(_args("skyhook-ideal", c_sky=2000.0), CAR)
    assert digest(ideal) == digest(make("skyhook", CAR, ideal=True, c_sky=2000.0)) and ideal.model is CAR
    assert digest(cli._controller(_args("skyhook"), CAR)) == digest(make("skyhook", CAR))
    assert digest(cli._controller(_args("lqr", u_max=2000.0, speed=30.0), CAR)) == \
        digest(make("lqr", CAR, u_max=2000.0, speed=30.0))
    assert digest(cli._controller(_args("psmc"), CAR)) == digest(make("psmc", CAR))
    assert isinstance(cli._controller(_args("passive"), CAR), js.controllers.Passive)


def test_the_pareto_starts_and_the_shipped_recipes_state_the_skyhook_form():
    from jaxsusp import pareto

    assert pareto.PARETO_FAMILIES["skyhook"].options == dict(c_sky=3000.0, ideal=True, u_max=3000.0)
    # every shipped recipe states the Skyhook form it tunes (tuning's start was the ideal form at 3 kN)
    import tomllib

    for name in ("skyhook_csky.toml", "pareto_fronts.toml"):
        with open(os.path.join(ROOT, "tuning", name), "rb") as f:
            recipe = tomllib.load(f)
        assert recipe["tune"]["family"] == "skyhook" and {"ideal", "u_max"} <= set(recipe["controller"]), name


# ------------------------------------------------------------------ a user's controller in the jobs

def _folder_with_module(tmp_path):
    shutil.copy(os.path.join(HERE, "user_controllers.py"), tmp_path / "user_controllers.py")
    return tmp_path


def test_a_user_recipe_names_dotted_leaves_and_its_errors_name_key_and_line(tmp_path):
    folder = _folder_with_module(tmp_path)
    head = ("[tune]\nkind = 'user_controllers:hybrid'\nparameters = ['c_sky', 'model.c1', 'vehicle.c1']\n"
            "[controller]\nc_gnd = [100.0, 200.0, 300.0, 400.0]\n")
    (folder / "r.toml").write_text(head)
    recipe = tune.load_recipe(str(folder / "r.toml"))
    car, ctrl = tune.controller_from_recipe(recipe)
    assert os.path.samefile(inspect.getfile(type(ctrl)), folder / "user_controllers.py") and float(ctrl.c_gnd[3]) == 400.0
    assert tune.tunable_names(recipe["tune"]["kind"], ctrl) == tune.VEHICLE_TUNABLE + (
        "c_sky", "c_gnd", "model.m", "model.mu", "model.ks", "model.kn", "model.kt", "model.c1", "model.c2",
        "model.c3", "model.l", "model.Jx", "model.Jy", "model.a", "model.b", "model.g", "model.arb_front",
        "model.arb_rear")
    problem = tune.TuningProblem(family=recipe["tune"]["kind"], names=("c_sky", "model.c1"), base_vehicle=car,
                                 base_controller=ctrl, weights=tune.LossWeights())
    raw = {"c_sky": jnp.full(4, 1.0), "model.c1": jnp.asarray(-1.0)}
    _, moved = tune.apply(problem, raw)
    assert np.all(np.asarray(moved.c_sky) > np.asarray(ctrl.c_sky)) and float(moved.model.c1) < float(ctrl.model.c1)
    assert float(moved.model.ks) == float(ctrl.model.ks) and moved.c_gnd is ctrl.c_gnd
    for text, match in ((head.replace("'model.c1'", "'model.c9'"),
                         r"r\.toml:3: tune\.parameters: cannot tune 'model\.c9' for user_controllers:hybrid; allowed: "
                         r"vehicle\.c1, .*c_sky, c_gnd, model\.m"),
                        (head + "gain = 1.0\n", r"r\.toml:6: controller\.gain: hybrid\(\) got an unexpected keyword"),
                        (head.replace("[100.0,", "[-100.0,"), r"r\.toml:5: controller\.c_gnd: hybrid\.c_gnd = \[-100\.0"),
                        (head.replace("hybrid'", "nothing'"), r"r\.toml:2: tune\.kind: .* has no attribute 'nothing'")):
        (folder / "r.toml").write_text(text)
        with pytest.raises(ConfigError, match=match):
            tune.controller_from_recipe(tune.load_recipe(str(folder / "r.toml")))


SWEEP = """[sweep]
name = "user"
seed = 3
realisations = 2
duration = 0.5
warmup = 0.1
precision = "float64"
[road]
classes = ["C"]
speeds = [20.0]
[[controller]]
kind = "user_controllers:hybrid"
c_sky = [1000.0, 2000.0]
c_gnd = [[100.0, 200.0, 300.0, 400.0]]
"""


@pytest.mark.slow
def test_a_sweep_names_a_user_controller_next_to_it(tmp_path):
    from jaxsusp import sweep

    folder = _folder_with_module(tmp_path)
    (folder / "s.toml").write_text(SWEEP)
    defn = sweep.load_definition(str(folder / "s.toml"))
    assert [p.controller for p in defn.points] == ["user_controllers:hybrid"] * 2
    assert len(sweep._groups(defn)) == 1                  # one structure: one group, one program
    rows = sweep.run_sweep(str(folder / "s.toml"), str(tmp_path / "o"), progress=False)
    assert [r["ctrl_c_sky"] for r in rows] == [1000.0, 2000.0] and all(r["n"] == 2 for r in rows)
    assert rows[0]["ctrl_c_gnd"] == "100;200;300;400"
    assert rows[0]["heave_acc_wk_rms_mean"] != rows[1]["heave_acc_wk_rms_mean"]
    assert os.path.isfile(tmp_path / "o" / "results.csv")
    assert all(r["engine"] == "xla" for r in rows)      # the kernel does not know a user's controller
    # the module is part of the sweep's identity; a bad option names its line
    with open(folder / "user_controllers.py", "a") as f:
        f.write("\n# edited\n")
    assert sweep.load_definition(str(folder / "s.toml")).digest != defn.digest
    (folder / "s.toml").write_text(SWEEP.replace("c_sky = [1000.0, 2000.0]", "c_sky = [1000.0, -5.0]"))
    with pytest.raises(ConfigError, match=r"s\.toml:13: controller\[0\]\.c_sky: hybrid\.c_sky = \[-5\.0"):
        sweep.load_definition(str(folder / "s.toml"))
    (folder / "s.toml").write_text(SWEEP.replace("c_gnd", "c_ground"))
    with pytest.raises(ConfigError, match=r"s\.toml:14: controller\[0\]\.c_ground: .*unexpected keyword"):
        sweep.load_definition(str(folder / "s.toml"))


RECIPE = ("[tune]\nname = 'user'\nkind = 'user_controllers:hybrid'\nparameters = ['c_sky', 'c_gnd']\nsteps = 1\n"
          "mode = 'reverse'\nlearning_rate = 0.2\n[controller]\nu_max = 3000.0\n[roads]\nspeeds = [20.0]\n"
          "duration = 0.5\nwarmup = 0.1\nbatch = 2\nvalidation = 2\ncheckpoint_every = 100\n")


@pytest.mark.slow
def test_a_user_controller_is_tuned_resumed_and_rebuilt(tmp_path):
    import json

    (tmp_path / "recipes").mkdir()
    folder = _folder_with_module(tmp_path / "recipes")
    (folder / "r.toml").write_text(RECIPE)
    out = tmp_path / "o"
    first = tune.run_recipe(str(folder / "r.toml"), str(out), progress=False)
    assert len(first["history"]) == 1
    (folder / "r.toml").write_text(RECIPE.replace("steps = 1", "steps = 2"))    # extended: resumed from step 1
    res = tune.run_recipe(str(folder / "r.toml"), str(out), progress=False)
    assert [h["step"] for h in res["history"]] == [1, 2] and res["history"][0] == first["history"][0]
    assert res["engine"] == json.load(open(out / "tuned_parameters.json"))["engine"] == "xla"
    saved = json.load(open(out / "tuned_parameters.json"))["start_configuration"]
    assert saved["kind"] == "user_controllers:hybrid" and saved["options"] == {"u_max": 3000.0}
    assert saved["base_dir"] == str(folder)
    vehicle, controller = tune.load_tuned(out)
    assert os.path.samefile(inspect.getfile(type(controller)), folder / "user_controllers.py")
    assert jax.tree_util.tree_structure(controller) == jax.tree_util.tree_structure(res["controller"])
    for a, b in zip(jax.tree_util.tree_leaves(controller), jax.tree_util.tree_leaves(res["controller"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(controller.c_sky), np.full(4, 2000.0))     # it moved
