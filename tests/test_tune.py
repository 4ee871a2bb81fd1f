"""Gradient tuning through rollouts: gradients per parameter group, a known 1-D optimum, the article's
PSMC improved, a gradient-free baseline beaten, checkpoints resumed exactly, recipes validated."""

import math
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
    p = small(family, names, duration=2.0, warmup=0.5, batch=4, speeds=(20.0,), checkpoint_every=200)
    stream, scale = tune._roads(p, jax.random.PRNGKey(3), p.batch)
    raw = {n: 0.1 * jax.random.normal(jax.random.PRNGKey(i), jnp.shape(v)) for i, (n, v) in
           enumerate(tune.initial_raw(p).items())}
    f = lambda r: tune.loss_and_metrics(p, r, stream, scale)[0]  # noqa: E731
    g = jax.grad(f)(raw)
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
        _, gf = tune.gradient(p, raw, stream, scale, "forward")
        for n in names:
            np.testing.assert_allclose(gf[n], g[n], rtol=1e-6, atol=1e-12, err_msg=n)


@pytest.mark.slow
def test_skyhook_gradient_tuning_finds_the_grid_optimum():
    # deterministic descent on fixed roads, compared with a dense grid over c_sky on the same roads
    p = small("skyhook", ("c_sky",), fixed_roads=True, batch=8)
    res = tune.tune(p, 40, learning_rate=0.1, eval_every=40, progress=False, mode="forward")
    stream, scale = tune._roads(p, tune._train_key(p, 0), p.batch)
    grid = np.linspace(500.0, 12000.0, 47)
    value = jax.jit(lambda r: tune.loss_and_metrics(p, r, stream, scale)[0])
    c0 = float(p.base_controller.c_sky)
    losses = [float(value({"c_sky": jnp.asarray(math.log(math.expm1(c / c0)) - tune._C0)})) for c in grid]
    best = grid[int(np.argmin(losses))]
    tuned = float(res["controller"].c_sky)
    assert abs(tuned - best) <= 0.05 * best + (grid[1] - grid[0]) / 2, (tuned, best)
    assert float(value(res["raw"])) <= min(losses) + 1e-3 * abs(min(losses))


@pytest.mark.slow
def test_psmc_tuning_beats_the_article_parameters():
    p = small("psmc", ("k1", "k0", "R", "eta", "eps", "ref_hz"), batch=8, n_val=16)
    res = tune.tune(p, 25, learning_rate=0.15, eval_every=25, progress=False)
    before, after = res["before"], res["after"]
    assert after["loss"] < 0.8 * before["loss"], (before["loss"], after["loss"])
    assert after["susp_defl_peak"] < 0.08 and after["tyre_load_ratio"] < before["tyre_load_ratio"]
    assert after["force_peak"] <= 3000.0 + 1e-6


@pytest.mark.slow
def test_gradient_beats_random_search_at_equal_rollouts():
    p = small("psmc", ("k1", "R", "eps", "ref_hz"), batch=8, n_val=16)
    steps = 12
    grad = tune.tune(p, steps, learning_rate=0.15, eval_every=steps, progress=False, mode="reverse")
    # random search: one candidate per gradient step (a gradient costs more than a forward pass, so
    # this gives the baseline *more* rollouts per unit of compute, not fewer)
    rs = tune.random_search(p, steps, spread=1.0)
    assert grad["after"]["loss"] < rs["val"], (grad["after"]["loss"], rs["val"])


@pytest.mark.slow
def test_checkpoint_resumes_exactly(tmp_path):
    p = small("skyhook", ("c_sky",), duration=2.0, warmup=0.5, batch=4, speeds=(20.0,))
    full = tune.tune(p, 6, str(tmp_path / "full"), learning_rate=0.1, eval_every=3, progress=False,
                     mode="reverse", checkpoint_every_steps=1)
    part = str(tmp_path / "part")
    tune.tune(p, 3, part, learning_rate=0.1, eval_every=3, progress=False, mode="reverse", checkpoint_every_steps=1)
    resumed = tune.tune(p, 6, part, learning_rate=0.1, eval_every=3, progress=False, mode="reverse",
                        checkpoint_every_steps=1)
    np.testing.assert_array_equal(np.asarray(full["raw"]["c_sky"]), np.asarray(resumed["raw"]["c_sky"]))
    assert [h["train"] for h in full["history"]] == [h["train"] for h in resumed["history"]]


def test_nan_gradient_stops_with_the_step_named():
    p = small("skyhook", ("c_sky",), duration=2.0, warmup=0.5, batch=4, speeds=(20.0,))
    tuner = tune.Tuner(p)
    state = tuner.init()
    state["raw"] = {"c_sky": jnp.asarray(jnp.nan)}
    with pytest.raises(FloatingPointError, match=r"step 0: non-finite"):
        tuner.step(state, "reverse")


def test_tuners_share_programs_across_loss_weights_and_never_reuse_stale_ones():
    import dataclasses

    p = tune.make_problem("skyhook", ("c_sky",), duration=1.0, warmup=0.2, batch=2, n_val=2)
    w = p.weights
    # the field order is part of the checkpoints' identity strings: runs written before resume
    assert dataclasses.astuple(w) == (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.08, 1.0 / 3.0, 3000.0)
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


def test_auto_mode_does_not_try_forward_mode_where_its_floor_loses():
    assert tune.forward_mode_can_win(1, 0.1, 0.45) and not tune.forward_mode_can_win(11, 0.1, 0.6)
    # 60 fuzzy centres and widths: forward mode's floor is 61 loss evaluations, reverse mode ~5
    p = tune.make_problem("psmc", ("centres", "widths"), duration=0.5, warmup=0.1, batch=2, n_val=2)
    tuner = tune.Tuner(p, mode="auto")
    stream, scale = tune._roads(p, tune._train_key(p, 0), p.batch)
    assert tuner.choose_mode(tune.initial_raw(p), stream, scale) == "reverse"
    assert set(tuner.timings) == {"reverse"} and "60 tangents" in tuner.skipped


def test_recipes_load_and_errors_name_key_and_line(tmp_path):
    for name in ("psmc_article_road.toml", "skyhook_csky.toml", "pareto_fronts.toml"):
        r = tune.load_recipe(os.path.join(ROOT, "tuning", name))
        assert r["tune"]["parameters"]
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

    recipe = tmp_path / "r.toml"
    recipe.write_text("[tune]\nfamily = 'skyhook'\nparameters = ['c_sky']\nsteps = 3\nlearning_rate = 0.2\n"
                      "mode = 'forward'\n[roads]\nspeeds = [20.0]\nduration = 2.5\nwarmup = 0.5\nbatch = 4\n"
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
