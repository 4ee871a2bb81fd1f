"""Pareto fronts: a small front resumed, every road setting passed, the recipe's car used, a held folder refused."""

import json
import os

import numpy as np
import pytest

from jaxsusp import io, tune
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
