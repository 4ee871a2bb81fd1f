"""`jaxsusp tune FILE --out DIR`: one writer per output folder (real processes), sizes refused before
anything is written, the tuned pair rebuilt, each plant variant reported, an early stop recorded."""

import json
import os
import signal
import subprocess
import sys
import time
import warnings

import jax
import numpy as np
import pytest

from jaxsusp import io, tune
from jaxsusp.config import ConfigError
from tuning_helpers import ROOT, BASE, RECIPE, drifting, fake, fake_skyhook, rising, write_recipe as _recipe  # noqa: F401  (fixtures)


def _wait_for_holder(lock_path, pid, proc, timeout=120.0):
    """Wait until process ``pid`` has written itself into the lock file (it holds the lock then)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if os.path.exists(lock_path) and f"process {pid} " in open(lock_path).read():
            return
        assert proc.poll() is None, f"the run ended (rc {proc.returncode}) before taking the lock"
        time.sleep(0.1)
    raise AssertionError(f"process {pid} did not take {lock_path}")


@pytest.mark.slow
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
            tune.tune(fake_skyhook(), 1, str(out), progress=False, mode="reverse")
    assert sorted(os.listdir(out)) == [".lock"]


def test_a_huge_batch_is_refused_by_its_memory_even_with_allow_long(tmp_path):
    path = _recipe(tmp_path, RECIPE.replace("batch = 2", "batch = 1000000000"))
    with pytest.raises(ConfigError, match=r"roads\.batch"):
        tune.run_recipe(path, str(tmp_path / "o"), progress=False, allow_long=True)
    assert not os.path.exists(tmp_path / "o")


@pytest.mark.slow
def test_load_tuned_rebuilds_the_tuned_pair_and_its_validation_metrics(tmp_path):
    import json

    path = _recipe(tmp_path, BASE)
    out = tmp_path / "o"
    res = tune.run_recipe(path, str(out), progress=False)
    with open(out / "tuned_parameters.json") as f:
        saved = json.load(f)
    start = saved["start_configuration"]
    assert start["controller"]["class"] == "Skyhook" and start["controller"]["ideal"] is False
    assert start["controller"]["u_max"] == 3000.0 and start["controller_table"]["c_sky"] == 3000.0
    assert start["vehicle"]["c1"] == 1600.0 and start["parameters"] == ["c_sky", "vehicle.c1"]
    vehicle, controller = tune.load_tuned(out)
    for a, b in ((vehicle, res["vehicle"]), (controller, res["controller"])):
        assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # the loaded pair, simulated on the held-out roads, gives the recorded validation metrics
    problem, _ = tune.problem_from_recipe(tune.load_recipe(path))
    tuner = tune.Tuner(problem)
    m = tune.evaluate(problem, vehicle, controller, tuner.val_stream)
    for k in ("heave_acc_wk_rms", "tyre_load_ratio", "susp_defl_peak", "force_rms"):
        np.testing.assert_allclose(float(np.mean(np.asarray(m[k]))), saved["validation_after"][k], rtol=1e-9, err_msg=k)
    np.testing.assert_allclose(float(tune.loss_from_metrics(problem, m, tuner.val_scale)),
                               saved["validation_after"]["loss"], rtol=1e-9)
    # history.csv: the one step, validated, with both tuned values after it
    (row,) = _csv(out / "history.csv")
    assert list(row) == ["step", "train_loss", "val_loss", "c_sky", "vehicle.c1"] and row["step"] == "1"
    assert float(row["val_loss"]) == saved["validation_after"]["loss"]
    assert [float(row[n]) for n in ("c_sky", "vehicle.c1")] == [saved["tuned"]["c_sky"], saved["tuned"]["vehicle.c1"]]
    # the parameters' table (printed by jaxsusp tune, and parameters.md): each tuned value before and after
    table = res["tables"]["parameters.md"]
    assert (out / "parameters.md").read_text() == table
    for n in ("c_sky", "vehicle.c1"):
        (line,) = [r for r in table.splitlines() if r.startswith(f"| {n} |")]
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert [float(c) for c in cells[1:3]] == pytest.approx([saved["start"][n], saved["tuned"][n]], rel=1e-5)   # 6 digits
        assert cells[3] == "N s/m"
    with open(out / "parameter_trajectories.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_a_robust_run_reports_each_variant_and_robustness_py_evaluates_it_again(tmp_path):
    import csv
    import importlib.util

    text = ("[tune]\nname = 'tiny'\nfamily = 'skyhook'\nparameters = ['c_sky']\nsteps = 1\nlearning_rate = 0.2\n"
            "eval_every = 1\nmode = 'reverse'\n[roads]\nspeeds = [20.0]\nduration = 1.6\nwarmup = 0.5\nbatch = 4\n"
            "validation = 4\n[variants]\nm = [1300.0, 1900.0]\n")
    out = tmp_path / "o"
    res = tune.run_recipe(_recipe(tmp_path, text), str(out), progress=False)
    with open(out / "variants.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["m"]) for r in rows] == [1300.0, 1900.0]
    assert {"loss_before", "loss_after", "heave_ratio_after", "tyre_load_ratio_before"} <= set(rows[0])
    # equal shares of the validation roads: the run's validation loss is the mean of the variants'
    np.testing.assert_allclose(np.mean([float(r["loss_after"]) for r in rows]), res["after"]["loss"], rtol=1e-9)
    assert "| m |" in (out / "variants.md").read_text()
    # the evaluation script, on the run's own variants and validation roads, gives the run's own report
    spec = importlib.util.spec_from_file_location("robustness", os.path.join(ROOT, "tuning", "robustness.py"))
    robustness = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(robustness)
    again = robustness.evaluate_run(str(out), (("m", (1300.0, 1900.0)),), 4, seed=0)
    for mine, theirs in zip(res["after_by_variant"], again):
        for k in ("loss", "heave_ratio", "pitch_ratio", "tyre_load_ratio", "susp_defl_peak"):
            np.testing.assert_allclose(theirs[k], mine[k], rtol=1e-9, err_msg=k)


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


def _csv(path):
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_history_csv_has_a_row_per_step_with_every_tuned_scalar_and_a_resume_writes_the_same(tmp_path, drifting):

    p = fake("psmc", ("k1", "T"))
    kw = dict(progress=False, mode="reverse", eval_every=2, checkpoint_every_steps=1)
    full = tune.tune(p, 5, str(tmp_path / "full"), **kw)
    rows = _csv(tmp_path / "full" / "history.csv")
    assert list(rows[0]) == ["step", "train_loss", "val_loss", "k1[0]", "k1[1]", "k1[2]", "T"]
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5]
    assert [r["val_loss"] == "" for r in rows] == [True, False, True, False, False]     # validated: 2, 4, the last
    for k, r in enumerate(rows, start=1):       # each step's values: the raw variables after k steps, transformed
        vehicle, ctrl = tune.apply(p, {n: np.full(np.shape(v), 0.1 * k) for n, v in full["raw"].items()})
        np.testing.assert_allclose([float(r[f"k1[{i}]"]) for i in range(3)], np.asarray(ctrl.k1), rtol=1e-12)
        np.testing.assert_allclose(float(r["T"]), float(ctrl.T), rtol=1e-12)
        assert float(r["train_loss"]) == full["history"][k - 1]["train"]
    # stopped after 2 steps and resumed to 5: the same file as the uninterrupted run's
    tune.tune(p, 2, str(tmp_path / "part"), **kw)
    assert len(_csv(tmp_path / "part" / "history.csv")) == 2
    tune.tune(p, 5, str(tmp_path / "part"), **kw)
    assert (tmp_path / "part" / "history.csv").read_bytes() == (tmp_path / "full" / "history.csv").read_bytes()


def test_progress_is_shown_before_the_first_optimiser_step(tmp_path, drifting, capsys, monkeypatch):
    moved, before = tune.Tuner.step, []

    def step(self, state, mode):
        if not before:
            before.append(capsys.readouterr().err)
        return moved(self, state, mode)

    monkeypatch.setattr(tune.Tuner, "step", step)
    tune.tune(fake_skyhook(), 2, str(tmp_path), progress=True, mode="reverse", eval_every=1)
    lines = before[0].splitlines()
    # the bar, then a status line per stage before the first step (the loss, the gradient)
    assert len(lines) >= 3 and all(line.startswith("tune skyhook:") for line in lines), lines
    assert len({line.split("]", 1)[1] for line in lines}) == len(lines)    # each line says something new
