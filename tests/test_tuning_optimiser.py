"""The tuning loop: a known 1-D optimum, the article's PSMC improved, a gradient-free baseline beaten,
checkpoints resumed exactly, the gradient mode recorded and reused, a rising validation loss warned about or
stopped on."""

import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import tune
from tuning_helpers import small, fake_skyhook, rising  # noqa: F401  (a fixture)


@pytest.mark.slow
def test_skyhook_gradient_tuning_finds_the_grid_optimum():
    # deterministic descent on fixed roads, compared with a dense grid over c_sky on the same roads
    p = small("skyhook", ("c_sky",), fixed_roads=True, batch=4, n_val=4)     # tuned 1910, grid optimum 2000 +- 225
    res = tune.tune(p, 40, learning_rate=0.1, eval_every=40, progress=False, mode="forward")
    stream, scale = tune.draw_roads(p, tune.training_key(p, 0), p.batch)
    grid = np.linspace(500.0, 12000.0, 47)
    # the loss program tune() compiled for its validation (loss_and_metrics on as many roads as these)
    tuner = tune.Tuner(p)
    value = lambda r: tuner.value(r, stream, scale)[0]  # noqa: E731
    c0 = float(p.base_controller.c_sky)
    # raw values typed as the run's (a weakly typed scalar would compile the loss program again)
    losses = [float(value({"c_sky": jnp.asarray(math.log(math.expm1(c / c0)) - tune.C0, jnp.float64)})) for c in grid]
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
    # the problem of the next test (its loss and gradient programs; no passive reference compiled)
    p = fake_skyhook()
    with warnings.catch_warnings():           # a few steps on two roads may end above the start
        warnings.simplefilter("ignore", tune.RisingLossWarning)
        full = tune.tune(p, 6, str(tmp_path / "full"), learning_rate=0.1, eval_every=3, progress=False,
                         mode="reverse", checkpoint_every_steps=1)
        part = str(tmp_path / "part")
        tune.tune(p, 3, part, learning_rate=0.1, eval_every=3, progress=False, mode="reverse",
                  checkpoint_every_steps=1)
        resumed = tune.tune(p, 6, part, learning_rate=0.1, eval_every=3, progress=False, mode="reverse",
                            checkpoint_every_steps=1)
    np.testing.assert_array_equal(np.asarray(full["raw"]["c_sky"]), np.asarray(resumed["raw"]["c_sky"]))
    assert [h["train"] for h in full["history"]] == [h["train"] for h in resumed["history"]]
    assert (tmp_path / "part" / "history.csv").read_bytes() == (tmp_path / "full" / "history.csv").read_bytes()


@pytest.mark.slow
def test_the_mode_auto_chose_is_recorded_and_reused_on_resume(tmp_path, monkeypatch):
    def choose(self, raw, stream, scale):     # the timing's outcome, fixed (no forward-mode compile)
        self.timings, self.skipped = {"reverse": 1.0, "forward": 2.0}, None
        return "reverse"

    def refuse(self, *args):
        raise AssertionError("a resumed run timed the gradient modes again")

    p = fake_skyhook()
    with warnings.catch_warnings():           # one step on two roads may end above the start
        warnings.simplefilter("ignore", tune.RisingLossWarning)
        monkeypatch.setattr(tune.Tuner, "choose_mode", choose)
        assert tune.tune(p, 1, str(tmp_path), progress=False, mode="auto", eval_every=1)["mode"] == "reverse"
        monkeypatch.setattr(tune.Tuner, "choose_mode", refuse)
        resumed = tune.tune(p, 1, str(tmp_path), progress=False, mode="auto", eval_every=1)
    assert (resumed["mode"], resumed["timings"]) == ("reverse", {"reverse": 1.0, "forward": 2.0})
    template = tune.Tuner(p, mode="auto").init()
    assert tune.load_checkpoint(str(tmp_path / "checkpoint.npz"), template)["mode"]["mode"] == "reverse"


def test_a_rising_validation_loss_warns_and_the_run_goes_on(tmp_path, rising):
    with pytest.warns(tune.RisingLossWarning):
        res = tune.tune(fake_skyhook(), 6, str(tmp_path), progress=False, mode="reverse", eval_every=1, patience=2)
    assert res["stopped"] is None and len(res["history"]) == 6 and res["warnings"]


def test_a_rising_validation_loss_stops_the_run_where_asked(tmp_path, rising):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", tune.RisingLossWarning)
        res = tune.tune(fake_skyhook(), 6, str(tmp_path), progress=False, mode="reverse", eval_every=1, patience=2,
                        on_rising="stop")
        assert res["stopped"]["step"] == 2 and len(res["history"]) == 2 and res["stopped"]["reason"]
        rising.clear()                      # the same losses again: the stopped run stays stopped
        again = tune.tune(fake_skyhook(), 6, str(tmp_path), progress=False, mode="reverse", eval_every=1, patience=2,
                          on_rising="stop")
        assert again["stopped"]["step"] == 2 and len(again["history"]) == 2
        rising.clear()                      # warn only: it goes on from there
        on = tune.tune(fake_skyhook(), 6, str(tmp_path), progress=False, mode="reverse", eval_every=1, patience=2)
        assert on["stopped"] is None and len(on["history"]) == 6
