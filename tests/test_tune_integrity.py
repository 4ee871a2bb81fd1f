"""Tuning's integrity: one writer per output folder (real processes), sizes refused before anything
is compiled, broken checkpoints and tuned-parameter files named with the fix, a checkpoint's step
checked against its history, the gradient mode recorded and reused, a rising validation loss
warned about or stopped on."""

import json
import os
import signal
import subprocess
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import io, limits, tune
from jaxsusp.config import ConfigError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

RECIPE = ("[tune]\nname = 'tiny'\nfamily = 'skyhook'\nparameters = ['c_sky']\nsteps = 2\nmode = 'reverse'\n"
          "[roads]\nspeeds = [20.0]\nduration = 0.5\nwarmup = 0.1\nbatch = 2\nvalidation = 2\n"
          "checkpoint_every = 100\n")


def _recipe(tmp_path, text=RECIPE, name="r.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def fake(names=("c_sky",), **kw):
    """A skyhook TuningProblem without make_problem's compiled passive reference (unit reference)."""
    car = tune.VehicleParams.paper()
    base = dict(duration=0.5, warmup=0.1, batch=2, n_val=2, speeds=(20.0,), checkpoint_every=100)
    base.update(kw)
    ref = {a: {s: 1.0 for s in base["speeds"]} for a in ("heave", "pitch", "roll")}
    return tune.TuningProblem(family="skyhook", names=tuple(names), base_vehicle=car,
                              base_controller=tune.start_controller("skyhook", car), weights=tune.LossWeights(),
                              reference=ref, **base)


def stepped(tuner, state, n):
    """``state`` after ``n`` zero-gradient optimiser updates, with their history rows (no rollout)."""
    opt_state, raw = state["opt_state"], state["raw"]
    for _ in range(n):
        _, opt_state = tuner.opt.update(jax.tree_util.tree_map(jnp.zeros_like, raw), opt_state, raw)
    return dict(state, step=n, opt_state=opt_state, history=[dict(step=i + 1, train=1.0) for i in range(n)])


# ------------------------------------------------------------------------ one writer per folder


def _wait_for_holder(lock_path, pid, proc, timeout=120.0):
    """Wait until process ``pid`` has written itself into the lock file (it holds the lock then)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if os.path.exists(lock_path) and f"process {pid} " in open(lock_path).read():
            return
        assert proc.poll() is None, f"the run ended (rc {proc.returncode}) before taking the lock"
        time.sleep(0.1)
    raise AssertionError(f"process {pid} did not take {lock_path}")


def test_a_second_run_into_one_out_is_refused_naming_the_holder_and_a_killed_one_leaves_no_lock(tmp_path):
    import fcntl

    long = _recipe(tmp_path, RECIPE.replace("steps = 2", "steps = 1000000"))
    out = str(tmp_path / "o")
    lock = os.path.join(out, ".lock")
    with open(tmp_path / "first.log", "wb") as log:
        first = subprocess.Popen([sys.executable, "-m", "jaxsusp", "tune", long, "--out", out, "--quiet"], cwd=ROOT,
                                 stdout=log, stderr=subprocess.STDOUT)
    try:
        _wait_for_holder(lock, first.pid, first)
        first.send_signal(signal.SIGSTOP)          # it keeps the lock, and leaves the cores to the second run
        second = subprocess.run([sys.executable, "-m", "jaxsusp", "tune", long, "--out", out, "--quiet"], cwd=ROOT,
                                capture_output=True, text=True, timeout=300)
        assert second.returncode != 0 and str(first.pid) in second.stderr, second.stderr
        assert "Traceback" not in second.stderr
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    fd = os.open(lock, os.O_RDWR)                  # the kernel released the killed run's lock
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        os.close(fd)
    with io.output_lock(out, "jaxsusp tune"):      # and the next run takes the folder
        assert f"process {os.getpid()} " in open(lock).read()


def test_a_held_folder_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "o"
    with io.output_lock(out, "another run"):
        with pytest.raises(io.OutputLocked, match=str(os.getpid())):
            tune.run_recipe(_recipe(tmp_path), str(out), progress=False)
        with pytest.raises(io.OutputLocked, match=str(os.getpid())):
            tune.tune(fake(), 1, str(out), progress=False, mode="reverse")
    assert sorted(os.listdir(out)) == [".lock"]


def test_a_pareto_front_into_a_held_folder_is_refused(tmp_path):
    from jaxsusp import pareto

    out = tmp_path / "o"
    with io.output_lock(out, "another run"):
        with pytest.raises(io.OutputLocked, match=str(os.getpid())):
            pareto.run_pareto(_recipe(tmp_path), str(out), bounds=(0.3,), families=("passive",), progress=False)
    assert sorted(os.listdir(out)) == [".lock"]


# ------------------------------------------------------------------------ sizes, before compiling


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


def test_a_huge_batch_is_refused_by_its_memory_even_with_allow_long(tmp_path):
    path = _recipe(tmp_path, RECIPE.replace("batch = 2", "batch = 1000000000"))
    with pytest.raises(ConfigError, match=r"roads\.batch"):
        tune.run_recipe(path, str(tmp_path / "o"), progress=False, allow_long=True)
    assert not os.path.exists(tmp_path / "o")


def test_a_recipe_run_beyond_the_work_limit_needs_allow_long(tmp_path):
    recipe = tune.load_recipe(_recipe(tmp_path, RECIPE.replace("steps = 2", "steps = 1000000000")))
    with pytest.raises(ConfigError, match=r"tune\.steps"):
        tune.check_recipe_length(recipe)
    tune.check_recipe_length(recipe, allow_long=True)
    with pytest.raises(ConfigError, match=r"tune\.steps"):
        tune.run_recipe(recipe["path"], str(tmp_path / "o"), progress=False)
    assert not os.path.exists(tmp_path / "o")       # refused before the folder was made
    with pytest.raises(limits.LimitError, match="steps"):
        tune.tune(fake(), 10 ** 9, None, progress=False)


def test_library_sizes_are_refused_naming_the_parameter():
    for kw, name in ((dict(batch=10 ** 9), "batch"), (dict(n_val=10 ** 9), "n_val"), (dict(dt=1e-7), "dt"),
                     (dict(speeds=(200.0,)), "speeds")):
        with pytest.raises(limits.LimitError, match=name):
            tune.make_problem("skyhook", ("c_sky",), **dict(dict(duration=0.5, warmup=0.1, batch=2, n_val=2,
                                                                  speeds=(20.0,)), **kw))


# ------------------------------------------------------------------------ broken checkpoints


def _checkpoint(tmp_path, n=3):
    tuner = tune.Tuner(fake(), learning_rate=0.1, mode="reverse")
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
        tune.tune(fake(), 5, str(tmp_path), progress=False, learning_rate=0.1, mode="reverse")


def test_a_consistent_checkpoint_still_resumes(tmp_path):
    ckpt, template = _checkpoint(tmp_path)
    state = tune.load_checkpoint(ckpt, template)
    assert state["step"] == 3 and [h["step"] for h in state["history"]] == [1, 2, 3] and state["mode"] is None


# ------------------------------------------------------------------------ broken tuned_parameters.json


def _tuned_file(out):
    p = fake()
    os.makedirs(out, exist_ok=True)
    saved = dict(start_configuration=tune.start_configuration(p), raw={"c_sky": 0.25})
    io.write_json_atomic(os.path.join(out, "tuned_parameters.json"), saved)
    return saved


def test_load_tuned_rebuilds_a_good_file(tmp_path):
    _tuned_file(tmp_path)
    vehicle, controller = tune.load_tuned(tmp_path)
    assert float(controller.c_sky) > float(tune.start_controller("skyhook").c_sky)


@pytest.mark.parametrize("damage, named", [
    (lambda s: s["raw"].pop("c_sky"), "c_sky"),
    (lambda s: s["raw"].update(c_sky="abc"), "c_sky"),
    (lambda s: s["raw"].update(c_sky=[1.0, 2.0]), "c_sky"),
    (lambda s: s.pop("start_configuration"), "start_configuration"),
    (lambda s: s["start_configuration"]["controller"].pop("u_max"), "u_max"),
    (lambda s: s["start_configuration"].update(family="rocket"), "family"),
    (lambda s: s["start_configuration"]["vehicle"].update(m=-5.0), "tuned_parameters.json"),
])
def test_a_broken_tuned_parameters_file_is_named_with_the_key(tmp_path, damage, named):
    saved = _tuned_file(tmp_path)
    damage(saved)
    io.write_json_atomic(os.path.join(tmp_path, "tuned_parameters.json"), saved)
    with pytest.raises(io.BrokenFileError, match="tuned_parameters.json") as e:
        tune.load_tuned(tmp_path)
    assert named in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("text", ["", "{not json", "[1, 2]", "\xff\xfe"])
def test_a_garbled_tuned_parameters_file_is_named(tmp_path, text):
    (tmp_path / "tuned_parameters.json").write_bytes(text.encode("latin-1"))
    with pytest.raises(io.BrokenFileError, match="tuned_parameters.json"):
        tune.load_tuned(tmp_path)
    with pytest.raises(io.BrokenFileError, match="tuned_parameters.json"):
        tune.load_tuned(tmp_path / "missing")


# ------------------------------------------------------------------------ the gradient mode chosen


def test_the_mode_auto_chose_is_recorded_and_reused_on_resume(tmp_path, monkeypatch):
    def choose(self, raw, stream, scale):     # the timing's outcome, fixed (no forward-mode compile)
        self.timings, self.skipped = {"reverse": 1.0, "forward": 2.0}, None
        return "reverse"

    def refuse(self, *args):
        raise AssertionError("a resumed run timed the gradient modes again")

    p = fake()
    with warnings.catch_warnings():           # one step on two roads may end above the start
        warnings.simplefilter("ignore", tune.RisingLossWarning)
        monkeypatch.setattr(tune.Tuner, "choose_mode", choose)
        assert tune.tune(p, 1, str(tmp_path), progress=False, mode="auto", eval_every=1)["mode"] == "reverse"
        monkeypatch.setattr(tune.Tuner, "choose_mode", refuse)
        resumed = tune.tune(p, 1, str(tmp_path), progress=False, mode="auto", eval_every=1)
    assert (resumed["mode"], resumed["timings"]) == ("reverse", {"reverse": 1.0, "forward": 2.0})
    template = tune.Tuner(p, mode="auto").init()
    assert tune.load_checkpoint(str(tmp_path / "checkpoint.npz"), template)["mode"]["mode"] == "reverse"


# ------------------------------------------------------------------------ a rising validation loss


@pytest.fixture
def rising(monkeypatch):
    """Tuner steps that leave the parameters as they are and a validation loss that rises at every
    evaluation (no rollout is compiled)."""
    calls = []

    def step(self, state, mode):
        raw = state["raw"]
        _, opt_state = self.opt.update(jax.tree_util.tree_map(jnp.zeros_like, raw), state["opt_state"], raw)
        return dict(state, step=state["step"] + 1, opt_state=opt_state), 1.0

    def validation(self, raw):
        calls.append(1)
        return float(len(calls)), {}

    monkeypatch.setattr(tune.Tuner, "step", step)
    monkeypatch.setattr(tune.Tuner, "validation", validation)
    return calls


def test_a_rising_validation_loss_warns_and_the_run_goes_on(tmp_path, rising):
    with pytest.warns(tune.RisingLossWarning):
        res = tune.tune(fake(), 6, str(tmp_path), progress=False, mode="reverse", eval_every=1, patience=2)
    assert res["stopped"] is None and len(res["history"]) == 6 and res["warnings"]


def test_a_rising_validation_loss_stops_the_run_where_asked(tmp_path, rising):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", tune.RisingLossWarning)
        res = tune.tune(fake(), 6, str(tmp_path), progress=False, mode="reverse", eval_every=1, patience=2,
                        on_rising="stop")
        assert res["stopped"]["step"] == 2 and len(res["history"]) == 2 and res["stopped"]["reason"]
        rising.clear()                      # the same losses again: the stopped run stays stopped
        again = tune.tune(fake(), 6, str(tmp_path), progress=False, mode="reverse", eval_every=1, patience=2,
                          on_rising="stop")
        assert again["stopped"]["step"] == 2 and len(again["history"]) == 2
        rising.clear()                      # warn only: it goes on from there
        on = tune.tune(fake(), 6, str(tmp_path), progress=False, mode="reverse", eval_every=1, patience=2)
        assert on["stopped"] is None and len(on["history"]) == 6


def test_a_recipe_records_that_it_stopped_early(tmp_path, rising):
    path = _recipe(tmp_path, RECIPE.replace("steps = 2", "steps = 4\neval_every = 1\npatience = 2\n"
                                                             "on_rising = 'stop'"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", tune.RisingLossWarning)
        tune.run_recipe(path, str(tmp_path / "o"), progress=False)
    with open(tmp_path / "o" / "tuned_parameters.json") as f:
        saved = json.load(f)
    assert saved["stopped_early"]["step"] == 2 and saved["warnings"]
    bad = _recipe(tmp_path, RECIPE.replace("steps = 2", "steps = 2\non_rising = 'explode'"), "bad.toml")
    with pytest.raises(ConfigError, match=r"tune\.on_rising"):
        tune.load_recipe(bad)
