"""tuning/preview_findings.py: the best point of a family is the most comfortable one within the bounds;
on a small front it measures the finished families on held-out roads, says which are not yet run, and
writes its tables."""

import csv
import importlib.util
import os

import numpy as np
import pytest

from jaxsusp import pareto, tune
from tuning_helpers import ROOT, write_recipe


def _script():
    spec = importlib.util.spec_from_file_location("preview_findings", os.path.join(ROOT, "tuning",
                                                                                     "preview_findings.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _point(bound, comfort, tyre, travel=0.05, rate=5e4):
    return dict(bound=bound, row=dict(comfort_ratio=comfort, tyre_load_ratio=tyre, travel_peak=travel,
                                      force_rate_rms=rate))


def test_the_best_point_is_the_most_comfortable_within_every_bound():
    pf = _script()
    loss = tune.LossWeights(force_rate=1.0, force_rate_limit=1e5)
    points = [_point(0.25, 0.70, 0.24), _point(0.33, 0.60, 0.33), _point(0.45, 0.40, 0.40),     # tyre load > 1/3
              _point(0.35, 0.50, 0.30, travel=0.09), _point(0.36, 0.55, 0.30, rate=2e5)]      # travel, force rate
    assert pf.best_point(points, loss)["bound"] == 0.33
    assert pf.best_point(points[2:], loss) is None


#: a front of one passive point: one step on two half-second roads
TINY = ("[tune]\nfamily = 'lqr'\nparameters = ['w_acc']\nsteps = 1\nlearning_rate = 0.1\nmode = 'reverse'\n"
        "[roads]\nspeeds = [20.0]\nduration = 0.5\nwarmup = 0.1\nbatch = 2\nvalidation = 2\n"
        "checkpoint_every = 100\n[loss]\ntyre_bound = 0.3333333\n[pareto]\nfamilies = ['passive', 'policy']\n")


@pytest.mark.slow
def test_a_small_front_is_measured_on_held_out_roads_and_its_missing_families_named(tmp_path, capsys):
    pf = _script()
    recipe = write_recipe(tmp_path, TINY)
    front, out = str(tmp_path / "front"), str(tmp_path / "findings")
    pareto.run_pareto(recipe, front, bounds=(0.3333333,), families=("passive",), progress=False)
    best, carry, pairs = pf.main([front, "--recipe", recipe, "--bounds", "0.3333333", "--roads", "2",
                                  "--duration", "0.5", "--warmup", "0.1", "--out", out])
    by_family = {r["family"]: r for r in best}
    passive = by_family["passive"]
    assert passive["status"] == "measured" and passive["force_peak"] == 0.0
    assert all(np.isfinite(passive[k]) and passive[k] > 0 for k in ("heave_ratio", "pitch_ratio", "roll_ratio",
                                                                     "comfort", "comfort_iso"))
    np.testing.assert_allclose(passive["comfort"], np.mean([passive[f"{a}_ratio"] for a in ("heave", "pitch",
                                                                                           "roll")]))
    assert by_family["policy"]["status"] == "not yet run" and carry == []
    assert {r["status"] for r in pairs} == {"not yet run"}
    with open(os.path.join(out, "best_points.csv"), encoding="utf-8") as f:
        assert [r["family"] for r in csv.DictReader(f)] == ["passive", "policy"]
    assert os.path.getsize(os.path.join(out, "preview_findings.md")) > 0
    assert "not yet run" in capsys.readouterr().out
