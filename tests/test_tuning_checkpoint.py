"""Checkpoints: resumed only into the run that wrote it, broken ones refused naming the file."""

import numpy as np
import pytest

from jaxsusp import io, tune
from tuning_helpers import fake, fake_skyhook, stepped
from errors import raises_naming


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
    others = [(("start controller",), dataclasses.replace(p, base_controller=c.replace(c_sky=c.c_sky * 2)), {}),
              (("start controller",), dataclasses.replace(p, base_controller=c.replace(u_max=c.u_max / 6)), {}),
              (("start controller",), dataclasses.replace(p, base_controller=c.replace(ideal=False)), {}),
              (("warmup", "0.2", "0.5"), dataclasses.replace(p, warmup=0.5), {}),
              (("checkpoint_every", "100", "50"), dataclasses.replace(p, checkpoint_every=50), {}),
              (("truncate", "False", "True"), dataclasses.replace(p, truncate=True), {}),
              (("fixed_roads", "False", "True"), dataclasses.replace(p, fixed_roads=True), {}),
              (("learning_rate", "0.1", "0.5"), p, dict(learning_rate=0.5)),
              (("clip", "1.0", "2.0"), p, dict(clip=2.0)),
              (("mode", "reverse", "auto"), p, dict(mode="auto"))]
    for what, q, kw in others:
        settings = dict(dict(learning_rate=0.1, mode="reverse"), **kw)
        template = tune.Tuner(q, **settings).init()
        with raises_naming(ValueError, ckpt, "--out", *what):
            tune.load_checkpoint(ckpt, template)
    # tune() refuses it too, before compiling anything; and a run past the steps asked for
    with raises_naming(ValueError, "learning_rate", "0.1", "0.5"):
        tune.tune(p, 5, str(tmp_path), progress=False, learning_rate=0.5, mode="reverse")
    with raises_naming(tune.TuningError, ckpt, "step 3", "2 steps"):
        tune.tune(p, 2, str(tmp_path), progress=False, learning_rate=0.1, mode="reverse")
    # a checkpoint of the format before (no record of the start and the optimiser) is refused
    tune.save_checkpoint(ckpt, dict(state, identity="skyhook:c_sky,vehicle.c1:C:(20.0,):1.0:0.001:2:2:0:(1.0,)"))
    with raises_naming(ValueError, ckpt, "--out"):
        tune.load_checkpoint(ckpt, state)


def test_the_start_digest_of_a_car_without_anti_roll_bars_is_the_one_before_them():
    """A checkpoint's and a Pareto point's identity hash the start car and controller: without bars (0,
    the default) the digests are those written before the bars' fields existed, so those runs resume
    (the values below were computed then); a car with a bar is another start."""
    import jax.numpy as jnp

    import jaxsusp as js
    from jaxsusp.tuning.checkpoint import digest

    car = js.VehicleParams.paper()
    assert digest((car, js.controllers.passive())) == "2a38ab4b6128c16e"
    assert digest((car, js.controllers.lqr(car))) == "9182519220aee480"
    assert digest((car, js.controllers.psmc(car))) == "4d4253319016024f"
    assert digest((car.replace(actuator_tau=jnp.asarray(0.01)), js.controllers.skyhook(3000.0))) == "334ef122b8d3e802"
    assert digest((car.replace(arb_rear=jnp.asarray(1.0)), js.controllers.passive())) != "2a38ab4b6128c16e"


def _checkpoint(tmp_path, n=3):
    tuner = tune.Tuner(fake_skyhook(), learning_rate=0.1, mode="reverse")
    template = tuner.init()
    ckpt = str(tmp_path / "checkpoint.npz")
    tune.save_checkpoint(ckpt, stepped(tuner, template, n))
    return ckpt, template


def _rewrite(path, change):
    arrays = io.load_npz(path)
    change(arrays)
    io.save_npz_atomic(path, arrays)        # a valid checksum: only the consistency checks can refuse it


def _truncate(p):
    data = open(p, "rb").read()
    open(p, "wb").write(data[:len(data) // 2])


def _flip(p):
    data = bytearray(open(p, "rb").read())
    data[len(data) // 2] ^= 0x10
    open(p, "wb").write(bytes(data))


@pytest.mark.parametrize("damage", [
    lambda p: open(p, "wb").close(),                                                # empty
    _truncate,                                                                      # truncated
    _flip,                                                                          # bit-flipped
    lambda p: np.savez(p, step=np.asarray(3)),                                      # foreign: no checksum
    lambda p: _rewrite(p, lambda a: a.pop("opt/0000")),                             # an optimiser array gone
    lambda p: _rewrite(p, lambda a: a.update(step=np.asarray(1))),                  # step set back
    lambda p: _rewrite(p, lambda a: a.update(history=a["history"][:1], step=np.asarray(1))),   # and its history
    lambda p: _rewrite(p, lambda a: a.update({"raw/c_sky": np.zeros(3)})),          # another shape
    lambda p: _rewrite(p, lambda a: a.update(mode=np.frombuffer(b"nonsense", np.uint8))),
], ids=["empty", "truncated", "bit-flipped", "foreign", "missing-array", "step-set-back",
        "step-and-history-set-back", "wrong-shape", "bad-mode-record"])
def test_a_broken_checkpoint_is_refused_naming_the_file(tmp_path, damage):
    ckpt, template = _checkpoint(tmp_path)
    damage(ckpt)
    for _ in range(2):                      # every resume says the same, and the file is kept as it is
        before = open(ckpt, "rb").read()
        with pytest.raises(io.BrokenFileError, match="checkpoint.npz") as e:
            tune.load_checkpoint(ckpt, template)
        assert "\n" not in str(e.value) and open(ckpt, "rb").read() == before
    with pytest.raises(io.BrokenFileError, match="checkpoint.npz"):
        tune.tune(fake_skyhook(), 5, str(tmp_path), progress=False, learning_rate=0.1, mode="reverse")


def test_a_consistent_checkpoint_still_resumes(tmp_path):
    ckpt, template = _checkpoint(tmp_path)
    state = tune.load_checkpoint(ckpt, template)
    assert state["step"] == 3 and [h["step"] for h in state["history"]] == [1, 2, 3] and state["mode"] is None


def test_a_checkpoint_keeps_each_steps_tuned_values_and_one_written_before_them_still_resumes(tmp_path):
    tuner = tune.Tuner(fake_skyhook(), learning_rate=0.1, mode="reverse")
    template = tuner.init()
    state = stepped(tuner, template, 2)
    state["history"] = [dict(h, params={"c_sky": 3000.0 + h["step"]}) for h in state["history"]]
    ckpt = str(tmp_path / "checkpoint.npz")
    tune.save_checkpoint(ckpt, state)
    loaded = tune.load_checkpoint(ckpt, template)
    assert [h["params"] for h in loaded["history"]] == [{"c_sky": 3001.0}, {"c_sky": 3002.0}]
    assert tune.history_rows(loaded)["c_sky"] == [3001.0, 3002.0]
    _rewrite(ckpt, lambda a: a.pop("history_params"))          # as written before the values were kept
    old = tune.load_checkpoint(ckpt, template)
    assert [h["step"] for h in old["history"]] == [1, 2] and not any("params" in h for h in old["history"])
    assert tune.history_rows(old)["c_sky"] == [None, None]     # history.csv: empty cells
    _rewrite(ckpt, lambda a: a.update(history_params=np.zeros((1, 1))))
    with pytest.raises(io.BrokenFileError, match="checkpoint.npz"):
        tune.load_checkpoint(ckpt, template)
