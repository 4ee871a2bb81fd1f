"""The tuner: a non-finite step named, programs shared across loss weights, the gradient mode chosen."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import tune
from errors import raises_naming


#: the roads of every problem here: one compiled passive reference for all of them
SHAPES = dict(duration=1.0, warmup=0.2, batch=2, n_val=2)


@pytest.mark.slow
def test_nan_gradient_stops_with_the_step_named():
    p = tune.make_problem("skyhook", ("c_sky",), **SHAPES)
    tuner = tune.Tuner(p)
    state = tuner.init()
    state["raw"] = {"c_sky": jnp.asarray(jnp.nan, jnp.float64)}     # typed as initial_raw's: the program of a run
    # the step that failed, numbered as in the history and the loss curve (1 for the first); a
    # ValueError, so the command line prints it as one line
    with raises_naming(tune.NonFiniteError, "step 1") as e:
        tuner.step(state, "reverse")
    assert isinstance(e.value, ValueError) and isinstance(e.value, FloatingPointError)


def test_tuners_share_programs_across_loss_weights_and_never_reuse_stale_ones():
    import dataclasses

    p = tune.make_problem("skyhook", ("c_sky",), **SHAPES)
    w = p.weights
    # the field order is part of the checkpoints' identity strings: runs written before resume
    assert tune.weights_identity(w) == (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.08, 1.0 / 3.0, 3000.0)
    assert tune.weights_identity(dataclasses.replace(w, force_rate=1.0)) == (
        1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.08, 1.0 / 3.0, 3000.0, 1.0, 1e5)      # appended fields in use
    other = dataclasses.replace(p, weights=dataclasses.replace(w, tyre_bound=0.2, tyre=10.0, heave=2.0))
    key = tune.ProgramKey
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
    # (1 s: five whole checkpoint chunks of 200 steps; a remainder chunk is compiled as a second body)
    p = tune.make_problem("psmc", ("centres", "widths"), **SHAPES)
    tuner = tune.Tuner(p, mode="auto")
    stream, scale = tune.draw_roads(p, tune.training_key(p, 0), p.batch)
    assert tuner.choose_mode(tune.initial_raw(p), stream, scale) == "reverse"
    assert set(tuner.timings) == {"reverse"} and "60 tangents" in tuner.skipped
