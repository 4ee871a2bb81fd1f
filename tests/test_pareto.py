"""Pareto fronts: a small front resumed, every road setting passed, the recipe's car used, a held folder refused;
the preview LQR and policy families: their starts and settings, the rear preview on the front's roads, a front of
them resumed and a changed preview refused."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import io, tune
from jaxsusp.controllers import make
from tuning_helpers import BASE, write_recipe as _recipe
from errors import raises_naming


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
    with raises_naming(ValueError, "learning_rate", "0.2", "0.5"):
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
                                                       tune.digest((seen[0], tune.start_controller("passive")))),
                       row={"family": "passive"}), f)
    recipe.write_text(text + "[vehicle]\nm = 1800.0\n")
    pareto.pareto_front(tune.load_recipe(str(recipe)), (0.3,), ("passive",), out_dir=out, progress=False)
    assert [float(v.m) for v in seen] == [float(seen[0].m), 1800.0]     # retuned on the heavier car


def test_a_pareto_front_into_a_held_folder_is_refused(tmp_path):
    from jaxsusp import pareto

    out = tmp_path / "o"
    with io.output_lock(out, "another run"):
        with pytest.raises(io.OutputLocked, match=str(os.getpid())):
            pareto.run_pareto(_recipe(tmp_path), str(out), bounds=(0.3,), families=("passive",), progress=False)
    assert sorted(os.listdir(out)) == [".lock"]


# ---- the preview LQR and policy families

#: a recipe of tiny points whose [pareto] table names two of the new families, one with its own optimiser settings
FRONT = ("[tune]\nfamily = 'lqr'\nparameters = ['w_acc']\nsteps = 1\nlearning_rate = 0.1\nmode = 'reverse'\n"
         "[roads]\nspeeds = [15.0, 20.0]\nduration = 0.5\nwarmup = 0.1\nbatch = 2\nvalidation = 2\n"
         "checkpoint_every = 100\n[pareto]\nfamilies = ['preview_lqr_wheelbase', 'policy_5m']\n"
         "[pareto.policy_5m]\nlearning_rate = 0.005\nsteps = 2\n")


def _fake_tune(seen):
    def fake_tune(problem, n_steps, point_dir, **kw):      # the set-up, not the optimisation, is tested here
        seen.append((problem, n_steps, kw))
        after = {k: 1.0 for k in ("heave_acc_wk_rms", "pitch_acc_we_rms", "roll_acc_we_rms", "tyre_load_ratio",
                                  "susp_defl_peak", "force_rms", "force_rate_rms", "loss")}
        return dict(after=after, mode=kw["mode"])
    return fake_tune


def test_the_new_families_start_as_their_table_says_with_their_own_settings(tmp_path, monkeypatch):
    from jaxsusp import pareto
    from jaxsusp.controllers import PreviewLQR, PreviewPolicy

    assert {"preview_lqr_wheelbase", "preview_lqr_2m", "preview_lqr_5m", "preview_lqr_10m", "policy",
            "policy_5m"} <= set(pareto.PARETO_FAMILIES)
    seen = []
    monkeypatch.setattr(pareto, "tune", _fake_tune(seen))
    recipe = tune.load_recipe(_recipe(tmp_path, FRONT))
    rows = pareto.pareto_front(recipe, (0.3,), progress=False)        # the recipe's families
    assert [r["family"] for r in rows] == ["preview_lqr_wheelbase", "policy_5m"]
    (lqr, lqr_steps, lqr_kw), (pol, pol_steps, pol_kw) = seen
    assert lqr.family == "preview_lqr" and lqr.names == ("w_acc", "w_defl", "w_tyre", "w_force")
    ctrl = lqr.base_controller
    assert isinstance(ctrl, PreviewLQR) and ctrl.preview.wheelbase and ctrl.preview.lookahead == 0.0
    assert float(ctrl.speed) == 20.0 and ctrl.dt == 1e-3                      # designed for the fastest road
    assert (lqr_steps, lqr_kw["learning_rate"]) == (1, 0.1)
    assert pol.family == "policy" and pol.names == ("weights",)
    ctrl = pol.base_controller
    assert isinstance(ctrl, PreviewPolicy) and ctrl.preview.wheelbase and ctrl.preview.lookahead == 5.0
    assert (pol_steps, pol_kw["learning_rate"], pol_kw["mode"]) == (2, 0.005, "reverse")   # [pareto.policy_5m]
    for name, lookahead in (("preview_lqr_2m", 2.0), ("preview_lqr_5m", 5.0), ("preview_lqr_10m", 10.0)):
        ctrl = make("preview_lqr", None, **pareto.start_options(name, recipe))
        assert ctrl.preview.lookahead == lookahead and ctrl.preview.wheelbase
    assert make("policy", None, **pareto.start_options("policy", recipe)).preview is None
    # a family's preview is part of its points' identity
    ident = pareto._point_identity(recipe, "preview_lqr_5m", 0.3, 1, "d")
    assert ident != pareto._point_identity(recipe, "preview_lqr_5m", 0.3, 1, "d",
                                           options={**pareto.start_options("preview_lqr_5m", recipe), "noise": 0.01})


def test_a_front_names_an_unknown_family_or_setting(tmp_path):
    from jaxsusp import pareto
    from jaxsusp.config import ConfigError

    recipe = tune.load_recipe(_recipe(tmp_path, FRONT))
    for bad in (("lqr", "preview_lqr"), ("lqr", "lqr"), ()):
        with raises_naming(ValueError, "families"):
            pareto.pareto_front(recipe, (0.3,), bad, progress=False)
    for text, names in ((FRONT.replace("'policy_5m']", "'policy_3m']"), ("pareto.families", "policy_3m")),
                        (FRONT.replace("steps = 2", "steps = 0"), ("pareto.policy_5m.steps",)),
                        (FRONT.replace("steps = 2", "step = 2"), ("pareto.policy_5m.step",)),
                        (FRONT + "[pareto.lqr_9m]\nsteps = 2\n", ("pareto.lqr_9m",))):
        with raises_naming(ConfigError, "r.toml", *names):
            pareto.pareto_front(tune.load_recipe(_recipe(tmp_path, text)), (0.3,), progress=False)


class _RearReader(js.controllers.Controller):
    """A force on each wheel as large as the largest height its rear wheels' preview shows."""

    preview: js.controllers.Preview = js.controllers.static(None)
    name = "rear_reader"

    def update(self, state, obs):
        seen = jnp.max(jnp.abs(obs.preview[:, 2:]), axis=(0, 1))              # (B,)
        return 1e5 * jnp.broadcast_to(seen, obs.x.wheel.shape), state


def test_a_wheelbase_previewing_family_sees_the_rear_wheels_road_on_the_fronts_roads(tmp_path):
    from jaxsusp import pareto
    from jaxsusp.tuning.loss import draw_roads, evaluate

    recipe = tune.load_recipe(_recipe(tmp_path, FRONT))
    car = js.VehicleParams.paper()
    start = make("preview_lqr", car, **pareto.start_options("preview_lqr_wheelbase", recipe))
    problem = pareto.point_problem(recipe, "preview_lqr_wheelbase", 0.3, car, start)
    stream, _ = draw_roads(problem, jax.random.PRNGKey(0), 2)
    assert stream.layout == "delayed"
    m = evaluate(problem, car, _RearReader(preview=start.preview), stream)
    assert np.all(np.asarray(m["force_rms"]) > 0)                             # the rear preview is not empty


@pytest.mark.slow
def test_a_small_front_of_the_new_families_resumes_from_its_rows_and_refuses_another_preview(tmp_path, monkeypatch):
    from jaxsusp import pareto

    recipe = _recipe(tmp_path, FRONT.replace("speeds = [15.0, 20.0]", "speeds = [20.0]"))
    out = str(tmp_path / "o")
    # the previewing policy alone (its network reads the wheelbase and look-ahead preview; the recipe's
    # families and their settings are the table test's above, with the optimisation stood in)
    first = pareto.run_pareto(recipe, out, bounds=(0.3,), families=["policy_5m"], progress=False)
    assert [r["family"] for r in first] == ["policy_5m"]
    assert all(np.isfinite(r["comfort_ratio"]) and r["force_rms"] > 0 for r in first)
    ckpt = os.path.join(out, "points", "policy_5m_tyre0.3", "checkpoint.npz")
    stamp = os.stat(ckpt).st_mtime_ns
    assert pareto.run_pareto(recipe, out, bounds=(0.3,), families=["policy_5m"], progress=False) == first  # rows
    assert os.stat(ckpt).st_mtime_ns == stamp
    family = pareto.PARETO_FAMILIES["policy_5m"]
    monkeypatch.setitem(pareto.PARETO_FAMILIES, "policy_5m", family._replace(options={**family.options,
                                                                                       "lookahead": 4.0}))
    with raises_naming(ValueError, "start"):                                   # the checkpoint of another preview
        pareto.run_pareto(recipe, out, bounds=(0.3,), families=["policy_5m"], progress=False)
