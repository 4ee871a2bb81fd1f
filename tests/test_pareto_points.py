"""A finished front point read back: its row and its tuned controller, None for an unfinished point or one
of other settings, and the errors naming a bad family or bound."""

import csv
import os

import numpy as np
import pytest

from jaxsusp import pareto, tune
from errors import raises_naming
from tuning_helpers import write_recipe

#: one passive point of one step on two half-second roads
TINY = ("[tune]\nfamily = 'lqr'\nparameters = ['w_acc']\nsteps = 1\nlearning_rate = 0.1\nmode = 'reverse'\n"
        "[roads]\nspeeds = [20.0]\nduration = 0.5\nwarmup = 0.1\nbatch = 2\nvalidation = 2\n"
        "checkpoint_every = 100\n[pareto]\nfamilies = ['passive']\n")


@pytest.mark.slow
def test_a_finished_point_gives_its_row_and_tuned_controller_and_an_unfinished_one_none(tmp_path):
    path = write_recipe(tmp_path, TINY)
    recipe, out = tune.load_recipe(path), str(tmp_path / "front")
    assert pareto.load_point(recipe, out, "passive", 0.3) is None                  # not run yet
    rows = pareto.run_pareto(path, out, bounds=(0.3,), progress=False)
    point = pareto.load_point(recipe, out, "passive", 0.3)
    assert point["row"] == rows[0] and point["steps"] == 1
    with open(os.path.join(out, "points", "passive_tyre0.3", "history.csv"), encoding="utf-8") as f:
        last = list(csv.DictReader(f))[-1]
    np.testing.assert_allclose(float(point["vehicle"].c1), float(last["vehicle.c1"]), rtol=1e-12)
    assert float(point["vehicle"].c1) != 1600.0                                  # the tuned damper, not the start
    assert pareto.load_point(recipe, out, "passive", 0.4) is None                  # another bound: not run
    other = tune.load_recipe(write_recipe(tmp_path, TINY.replace("learning_rate = 0.1", "learning_rate = 0.2"),
                                          "other.toml"))
    assert pareto.load_point(other, out, "passive", 0.3) is None                   # the point of other settings


@pytest.mark.parametrize("family, bound, names", [("lqr_9m", 0.3, ("family", "lqr_9m")),
                                                  ("passive", 1.5, ("bounds", "1.5"))])
def test_load_point_names_a_bad_family_or_bound(tmp_path, family, bound, names):
    recipe = tune.load_recipe(write_recipe(tmp_path, TINY))
    with raises_naming(ValueError, *names):
        pareto.load_point(recipe, str(tmp_path), family, bound)
