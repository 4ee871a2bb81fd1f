"""The command line (jaxsusp.cli), result writers (jaxsusp.io), progress bar and plots."""

from __future__ import annotations

import contextlib
import io as _io
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxsusp import io, plots
from jaxsusp._progress import Progress, stages
from jaxsusp.cli import main
from jaxsusp.metrics import SUMMARY_UNITS
from errors import raises_naming

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SHORT = ["--duration", "3", "--warmup", "1"]


def _run(argv):
    out, err = _io.StringIO(), _io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


# ------------------------------------------------------------------------------------ simulate


@pytest.mark.slow
def test_simulate_prints_metrics_table(simulated):
    rc, stdout, stderr, _ = simulated
    assert rc == 0, stderr
    lines = stdout.splitlines()
    assert lines[0].split() == ["metric", "value", "unit"]
    assert set(lines[1]) <= {"-", " "}
    assert lines[-1] == "precision: float64"          # the table says what it was computed in
    rows = {ln.split()[0]: ln.split()[1:] for ln in lines[2:-1]}
    assert list(rows) == list(SUMMARY_UNITS)
    for name, (value, unit) in rows.items():
        assert np.isfinite(float(value)) and unit == SUMMARY_UNITS[name]
    assert float(rows["force_rms"][0]) > 0  # skyhook pushes
    assert "[1/4]" in stderr and "Traceback" not in stderr


def _png_size(path) -> tuple[int, int]:
    head = open(path, "rb").read(24)
    assert head[:8] == PNG_MAGIC
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def test_simulate_writes_csv_png_json(simulated):
    rc, _, _, out = simulated
    assert rc == 0
    # --format png,pdf: the figure in both formats; --dpi 50: the PNG's pixels are its inches x 50
    assert sorted(os.listdir(out)) == ["case.json", "metrics.csv", "time_histories.pdf", "time_histories.png"]
    assert (out / "time_histories.pdf").read_bytes()[:5] == b"%PDF-"
    assert _png_size(out / "time_histories.png") == (11 * 50, round((0.6 + 2.2 * 4) * 50))
    data = np.genfromtxt(out / "metrics.csv", names=True, delimiter=",", dtype=None,
                         encoding="utf-8")
    assert data.shape == ()  # one row
    for name in SUMMARY_UNITS:
        assert name in data.dtype.names and np.isfinite(data[name])
    assert str(data["controller"]) == "skyhook" and str(data["road_class"]) == "C"
    assert float(data["speed"]) == 15.0 and float(data["c_sky"]) == 2500.0
    assert float(data["gd_n0"]) == 256e-6 and int(data["seed"]) == 3
    assert (out / "time_histories.png").read_bytes()[:8] == PNG_MAGIC
    case = json.loads((out / "case.json").read_text())
    assert case["inputs"]["controller"] == "skyhook" and case["inputs"]["duration"] == 3.0
    assert case["inputs"]["u_max"] is None and case["inputs"]["precision"] == "float64"
    assert str(data["precision"]) == "float64"
    assert case["outputs"] == ["metrics.csv", "time_histories.png", "time_histories.pdf", "case.json"]
    assert case["versions"]["jax"] and case["versions"]["jaxsusp"]
    assert case["vehicle"]["m"] > 0


FIXTURE_CASE = ["--controller", "skyhook", "--c-sky", "2500", "--road-class", "C", "--speed", "15",
                *SHORT, "--seed", "3"]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("simulate")
    rc, stdout, stderr = _run(["simulate", *FIXTURE_CASE, "--format", "png,pdf", "--dpi", "50", "--out", str(out)])
    return rc, stdout, stderr, out


def _metrics_row(path):
    return np.genfromtxt(path, names=True, delimiter=",", dtype=None, encoding="utf-8")


@pytest.mark.slow
def test_simulate_runs_the_article_controllers(simulated, tmp_path):
    # same road as the fixture's skyhook case (seed, class, speed, duration): PSMC and LQR in
    # closed loop, at their default 3 kN force limit, both more comfortable than the passive car
    rows = {}
    for name in ("passive", "psmc", "lqr"):
        argv = ["simulate", *FIXTURE_CASE, "--no-plot", "--quiet", "--out", str(tmp_path / name)]
        argv[argv.index("skyhook")] = name
        del argv[argv.index("--c-sky"):argv.index("--c-sky") + 2]   # skyhook's only
        rc, _, stderr = _run(argv)
        assert rc == 0, stderr
        rows[name] = _metrics_row(tmp_path / name / "metrics.csv")
        assert str(rows[name]["controller"]) == name
    for name in ("psmc", "lqr"):
        assert float(rows[name]["heave_acc_rms"]) < float(rows["passive"]["heave_acc_rms"])
        assert 0 < float(rows[name]["force_peak"]) <= 3000.0 + 1e-9
        assert float(rows[name]["u_max"]) == 3000.0


@pytest.mark.slow
def test_simulate_float32_same_road_as_float64(simulated, tmp_path):
    rc, stdout, stderr = _run(["simulate", *FIXTURE_CASE, "--float32", "--no-plot", "--quiet",
                               "--out", str(tmp_path)])
    assert rc == 0, stderr
    assert stderr == ""  # --quiet
    assert sorted(os.listdir(tmp_path)) == ["case.json", "metrics.csv"]
    f32, f64 = _metrics_row(tmp_path / "metrics.csv"), _metrics_row(simulated[3] / "metrics.csv")
    assert str(f32["precision"]) == "float32" and str(f64["precision"]) == "float64"
    assert json.loads((tmp_path / "case.json").read_text())["inputs"]["precision"] == "float32"
    assert stdout.splitlines()[-1] == "precision: float32"
    for name in SUMMARY_UNITS:  # the same road: only float32 round-off separates them
        np.testing.assert_allclose(float(f32[name]), float(f64[name]), rtol=1e-3, err_msg=name)


def test_simulate_passive_independent_gd_number(tmp_path):
    rc, stdout, stderr = _run(["simulate", "--controller", "passive", *SHORT, "--no-plot", "--arb-front", "20000",
                               "--layout", "independent", "--road-class", "64e-6", "--out", str(tmp_path)])
    assert rc == 0, stderr
    data = _metrics_row(tmp_path / "metrics.csv")
    assert float(data["arb_front"]) == 20000.0 and float(data["arb_rear"]) == 0.0          # anti-roll bars
    assert json.loads((tmp_path / "case.json").read_text())["vehicle"]["arb_front"] == 20000.0
    assert float(data["force_rms"]) == 0.0 and str(data["layout"]) == "independent"
    assert float(data["gd_n0"]) == 64e-6 and float(data["road_class"]) == 64e-6
    assert float(data["tyre_liftoff_fraction"]) == 0.0 and data["tyre_liftoff"] in (False, "False")
    # c_sky and u_max do not apply: empty fields (numpy's dtype=None reads an all-empty column
    # as bool; the default float dtype reads it as nan, like pandas)
    floats = np.genfromtxt(tmp_path / "metrics.csv", names=True, delimiter=",")
    assert np.isnan(floats["c_sky"]) and np.isnan(floats["u_max"]) and floats["speed"] == 20.0


def test_simulate_with_a_tyre_that_can_leave_the_road(tmp_path):
    """Class E at 30 m/s throws the wheels: the one-sided tyre flies, and says how often (class H
    drives the suspension beyond 1 m: the run is flagged diverged and its metrics are NaN)."""
    rc, _, stderr = _run(["simulate", "--controller", "passive", *SHORT, "--no-plot", "--road-class", "E",
                          "--speed", "30", "--tyre-liftoff", "--out", str(tmp_path)])
    assert rc == 0, stderr
    case = json.loads((tmp_path / "case.json").read_text())
    assert case["inputs"]["tyre_liftoff"] is True and case["vehicle"]["tyre_liftoff"] is True
    assert float(_metrics_row(tmp_path / "metrics.csv")["tyre_liftoff_fraction"]) > 0.01


def test_the_parsers_defaults_are_complete():
    """``jaxsusp simulate`` and ``jaxsusp reproduce`` need no option: every value has a default."""
    from jaxsusp.cli import build_parser
    from jaxsusp.reproduce import HISTORY_WINDOW

    sim = build_parser().parse_args(["simulate"])
    assert (sim.controller, sim.road_class, sim.speed, sim.out) == ("psmc", "C", 20.0, "simulate-out")
    assert sim.duration > 0 and sim.precision == "float64" and sim.format == ("png",) and sim.dpi is None
    assert sim.window == plots.WINDOW
    rep = build_parser().parse_args(["reproduce"])
    assert rep.out == "results" and rep.window == HISTORY_WINDOW and rep.format == ("png",)
    parsed = build_parser().parse_args(["plot", "d", "--format", "svg,PNG,svg", "--dpi", "300"])
    assert parsed.format == ("svg", "png") and parsed.dpi == 300
    assert build_parser().parse_args(["simulate", "--window", "all"]).window is None


def test_helps_say_what_is_required_and_the_default_output(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "1000")            # argparse wraps at the terminal's width, hyphens too
    assert main(["simulate", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "No option is needed" in text and "(default: simulate-out" in text and "(default: psmc)" in text
    assert "(required)" not in text
    assert main(["reproduce", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "No option is needed" in text and "(default: results" in text and "(required)" not in text
    for command in (["sweep", "--help"], ["tune", "--help"], ["poles", "--help"]):
        assert main(command) == 0
        assert "(required)" in capsys.readouterr().out, command


@pytest.mark.slow
def test_simulate_runs_without_an_option(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, stdout, stderr = _run(["simulate", "--duration", "1"])       # the default warm-up: half of 1 s
    assert rc == 0, stderr
    out = tmp_path / "simulate-out"
    assert sorted(os.listdir(out)) == ["case.json", "metrics.csv", "time_histories.png"]
    case = json.loads((out / "case.json").read_text())["inputs"]
    assert case["controller"] == "psmc" and case["warmup"] == 0.5 and case["precision"] == "float64"
    assert str(_metrics_row(out / "metrics.csv")["precision"]) == "float64"
    assert stdout.splitlines()[-1] == "precision: float64"


def test_top_level_help_and_version(capsys):
    assert main(["--help"]) == 0
    assert "simulate" in capsys.readouterr().out
    assert main(["--version"]) == 0
    assert "jaxsusp" in capsys.readouterr().out


BASE = ["simulate", "--controller", "passive", *SHORT]


@pytest.mark.parametrize("argv, names", [
    (BASE + ["--speed", "-1"], "--speed"),
    (BASE + ["--speed", "fast"], "--speed"),
    (BASE + ["--road-class", "Z"], "--road-class"),
    (BASE + ["--road-class", "-1e-4"], "--road-class"),
    (["simulate", "--controller", "foo", *SHORT], "--controller"),
    (BASE + ["--dt", "0.01"], "dt"),
    (BASE + ["--warmup", "5"], "--warmup"),
    (BASE + ["--seed", "1.5"], "--seed"),
    (BASE + ["--control-dt", "0.0015"], "--control-dt: 0.0015 s must be a whole multiple"),
    (["sweep", "s.toml"], "--out"),                                 # required where there is no default
    (BASE + ["--format", "png,jpg"], "argument --format"),
    (BASE + ["--format", ","], "argument --format"),
    (BASE + ["--dpi", "0"], "argument --dpi"),
    (BASE + ["--dpi", "72.5"], "argument --dpi"),
    (BASE + ["--window", "-1"], "argument --window"),
    (["reproduce", "--format", "tiff"], "argument --format"),
    (BASE + ["--duration", "1.0005", "--warmup", "0"], "--duration: 1.0005 s is not a whole number of steps"),
    (BASE + ["--duration", "0.0004", "--warmup", "0"], "--duration: 0.0004 s is shorter than one step"),
    (BASE + ["--duration", "1", "--warmup", "0.9999"], "--warmup: 0.9999 s leaves no sample after the warm-up"),
    (["frobnicate"], "frobnicate"),
    # an option that does not apply is refused, not ignored (--c-sky has a default: only a given one)
    (BASE + ["--c-sky", "1000"], "argument --c-sky: applies to skyhook and skyhook-ideal only"),
    (BASE + ["--u-max", "100"], "argument --u-max: applies to the active controllers only"),
    (BASE + ["--actuator-tau", "0.02"], "argument --actuator-tau: applies to the active controllers only"),
    (BASE + ["--arb-rear", "-1"], "argument --arb-rear: must be >= 0 [N m/rad]"),
    (["simulate", "--controller", "skyhook", "--out", "x", "--actuator-tau", "0.0005"],
     "argument --actuator-tau: VehicleParams.actuator_tau = 0.0005 s is shorter than the time step dt = 0.001 s, "
     "which cannot resolve it; allowed: 0 (an ideal actuator) or actuator_tau >= dt"),
    (["simulate", "--controller", "skyhook", "--out", "x", "--actuator-tau", "-1"], "--actuator-tau"),
    # the car's own check of the step is not --actuator-tau's error
    (["simulate", "--controller", "skyhook", "--out", "x", "--actuator-tau", "0.02", "--dt", "0.01"],
     "jaxsusp: error: dt = 0.01 s is too coarse"),
    (["reproduce", "--actuator-tau", "0.02", "--dt", "0.01"], "jaxsusp: error: dt = 0.01 s is too coarse"),
    (["simulate", "--controller", "psmc", *SHORT, "--c-sky", "1000"], "--c-sky: applies to skyhook"),
    (["simulate", "--controller", "lqr", *SHORT, "--c-sky", "0"], "--c-sky: applies to skyhook"),
    (["reproduce", "--n-roads", "4", "--n-psd", "10"], "argument --n-psd: 10 must be between 1 and --n-roads = 4"),
    (["reproduce", "--n-roads", "4", "--n-psd", "0"], "argument --n-psd: 0 must be between 1"),
    (["reproduce", "--n-roads", "4", "--n-tradeoff", "5"], "argument --n-tradeoff: 5 must be between 1"),
    (["reproduce", "--n-roads", "1"], "argument --n-roads: 1 must be >= 2"),
    (["reproduce", "--actuator-tau", "0.0005"],
     "argument --actuator-tau: VehicleParams.actuator_tau = 0.0005 s is shorter than the time step dt = 0.001 s, "
     "which cannot resolve it; allowed: 0 (an ideal actuator) or actuator_tau >= dt"),
])
def test_bad_values_give_one_line_and_exit_2(argv, names, tmp_path, capsys):
    if "--out" not in argv and names != "--out":
        argv = argv + ["--out", str(tmp_path / "never")]
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("jaxsusp: error: ") and names in lines[0]
    assert "Traceback" not in captured.err and captured.out == ""
    assert not (tmp_path / "never").exists()  # nothing written for a refused case


def test_python_m_jaxsusp():
    env = dict(os.environ, MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, "-m", "jaxsusp", "--help"], capture_output=True,
                       text=True, env=env, timeout=120)
    assert r.returncode == 0 and "simulate" in r.stdout and r.stdout.startswith("usage: jaxsusp")
    r = subprocess.run([sys.executable, "-m", "jaxsusp", "simulate", "--controller", "skyhook",
                        "--road-class", "Z", "--out", "unused"], capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [r.stderr.strip()]
    assert r.stderr.startswith("jaxsusp: error: argument --road-class")


# ------------------------------------------------------------------------------------------ tune

@pytest.mark.slow
def test_tune_writes_parameters_curves_and_table_and_resumes(tmp_path):
    recipe = tmp_path / "r.toml"     # 1.6 s: whole checkpoint chunks of 200 steps (no remainder to compile)
    recipe.write_text("[tune]\nname = 'tiny'\nfamily = 'skyhook'\nparameters = ['c_sky']\nsteps = 2\n"
                      "learning_rate = 0.2\neval_every = 1\nmode = 'reverse'\n[roads]\nspeeds = [20.0]\nduration = 1.6\n"
                      "warmup = 0.5\nbatch = 2\nvalidation = 2\n")
    out = tmp_path / "o"
    rc, stdout, stderr = _run(["tune", str(recipe), "--out", str(out)])
    assert rc == 0, stderr
    assert stdout.split()[:8] == ["|", "metric", "|", "before", "|", "after", "|", "ratio"]   # markdown table
    assert "heave_acc_wk_rms" in stdout
    assert "gradient mode:" in stderr
    with open(out / "tuned_parameters.json") as f:
        res = json.load(f)
    assert res["family"] == "skyhook" and res["mode"] == "reverse" and res["mode_timings"] is None
    assert res["precision"] == "float64" and stdout.splitlines()[-1] == "precision: float64"
    assert res["tuned"]["c_sky"] != res["start"]["c_sky"] and res["validation_after"]["loss"] > 0
    # the tuned values before and after, the last table (then the precision); the progress output from
    # before the first step on
    last_row = [line for line in stdout.splitlines() if line.startswith("|")][-1]
    assert last_row.split()[:4] == ["|", "c_sky", "|", "3000"]
    assert f"{res['tuned']['c_sky']:.6g}" in last_row
    lines = stderr.splitlines()
    assert [i for i, line in enumerate(lines) if "1/2 step" in line][0] >= 4    # the recipe's stage, bar, statuses
    assert (out / "history.csv").read_text().splitlines()[0] == "step,train_loss,val_loss,c_sky"
    with open(out / "loss_curves.png", "rb") as f:
        assert f.read(8) == PNG_MAGIC
    table = np.genfromtxt(out / "before_after.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert {"loss", "heave_acc_wk_rms", "tyre_load_ratio"} <= set(table["metric"])
    assert np.all(np.isfinite(table["before"])) and np.all(np.isfinite(table["after"]))
    # the same command again: the finished run is taken from its checkpoint, not tuned again
    stamp = os.stat(out / "checkpoint.npz").st_mtime_ns
    rc, stdout2, stderr = _run(["tune", str(recipe), "--out", str(out), "--quiet"])
    assert rc == 0, stderr
    assert os.stat(out / "checkpoint.npz").st_mtime_ns == stamp and stdout2 == stdout


def test_tune_refuses_pareto_bounds_outside_0_1_before_compiling(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text("[tune]\nfamily = 'skyhook'\nparameters = ['c_sky']\n")
    for bound in ("0", "1", "1.5", "-0.2", "nan"):
        rc, stdout, stderr = _run(["tune", str(recipe), "--pareto", "--bounds", "0.3", bound, "--out",
                                   str(tmp_path / "o")])
        assert rc == 2 and stdout == "" and stderr.count("\n") == 1, (bound, stderr)
        assert stderr.startswith("jaxsusp: error: argument --bounds: ")
    assert not (tmp_path / "o" / "points").exists()


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["preview_lqr", "policy"])
def test_simulate_runs_a_previewing_controller(tmp_path, controller):
    rc, stdout, stderr = _run(["simulate", "--controller", controller, "--lookahead", "1", "--duration", "0.5",
                               "--warmup", "0.1", "--no-plot", "--quiet", "--out", str(tmp_path / "o")])
    assert rc == 0, stderr
    rows = {ln.split()[0]: ln.split()[1:] for ln in stdout.splitlines()[2:-1]}
    assert float(rows["force_rms"][0]) > 0
    rc, _, stderr = _run(["simulate", "--controller", "lqr", "--lookahead", "1", "--out", str(tmp_path / "p")])
    assert rc == 2 and "--lookahead" in stderr


def test_tune_refuses_bounds_without_pareto_before_anything_runs(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text("[tune]\nfamily = 'skyhook'\nparameters = ['c_sky']\n")
    rc, stdout, stderr = _run(["tune", str(recipe), "--bounds", "0.3", "--out", str(tmp_path / "o")])
    assert (rc, stdout, stderr) == (2, "", "jaxsusp: error: --bounds needs --pareto\n")
    assert not (tmp_path / "o").exists()
    rc, stdout, stderr = _run(["tune", str(recipe), "--families", "lqr", "--out", str(tmp_path / "o")])
    assert rc == 2 and "--families" in stderr and not (tmp_path / "o").exists()


def test_tune_pareto_takes_the_families_given_and_names_an_unknown_one(tmp_path, monkeypatch):
    from jaxsusp import pareto

    recipe = tmp_path / "r.toml"
    recipe.write_text("[tune]\nfamily = 'skyhook'\nparameters = ['c_sky']\n")
    seen = {}

    def fake(path, out_dir, **kw):
        seen.update(kw)
        return [{"family": f} for f in kw["families"]]

    monkeypatch.setattr(pareto, "run_pareto", fake)
    rc, stdout, _ = _run(["tune", str(recipe), "--pareto", "--families", "policy_5m", "preview_lqr_2m", "--out",
                          str(tmp_path / "o")])
    assert rc == 0 and seen["families"] == ["policy_5m", "preview_lqr_2m"] and "preview_lqr_2m" in stdout
    monkeypatch.undo()                          # the real front: it refuses the family before anything runs
    rc, stdout, stderr = _run(["tune", str(recipe), "--pareto", "--families", "policy_3m", "--out",
                               str(tmp_path / "o")])
    assert rc != 0 and "policy_3m" in stderr.splitlines()[-1] and "Traceback" not in stderr


def test_tune_stopped_by_a_non_finite_loss_prints_one_line(tmp_path, monkeypatch):
    from jaxsusp import tune

    def stopped(*args, **kwargs):
        raise tune.NonFiniteError("step 2: non-finite loss nan; lower the learning rate")

    monkeypatch.setattr(tune, "run_recipe", stopped)
    monkeypatch.delenv("JAXSUSP_TRACEBACK", raising=False)
    rc, stdout, stderr = _run(["tune", str(tmp_path / "r.toml"), "--out", str(tmp_path / "o")])
    # the loading line, then the error on one line (no traceback)
    assert (rc, stdout) == (2, "") and "Traceback" not in stderr
    assert stderr.splitlines()[-1] == "jaxsusp: error: step 2: non-finite loss nan; lower the learning rate"


# ------------------------------------------------------------------------------------------ io


def test_csv_rows_and_columns_roundtrip(tmp_path):
    x = [0.1 + 0.2, 1 / 3, -2.5e-300]
    path = tmp_path / "sub" / "t.csv"  # parent created
    io.write_csv_atomic(path, [{"a": x[0], "name": "p", "n": 1},
                               {"a": x[1], "name": "q", "n": 2, "extra": None},
                               {"a": x[2], "name": "r", "n": 3, "extra": np.float32(0.5)}])
    d = np.genfromtxt(path, names=True, delimiter=",", dtype=None, encoding="utf-8")
    assert d.dtype.names == ("a", "name", "n", "extra")
    assert list(d["a"]) == x  # repr precision: exact round trip
    assert list(d["name"]) == ["p", "q", "r"] and list(d["n"]) == [1, 2, 3]
    assert np.isnan(d["extra"][0]) and d["extra"][2] == 0.5
    assert os.listdir(path.parent) == ["t.csv"]

    io.write_csv_atomic(path, {"t": np.arange(3) * 0.1, "y": [1.0, float("nan"), float("inf")]})
    d = np.genfromtxt(path, names=True, delimiter=",")
    assert np.allclose(d["t"], [0, 0.1, 0.2]) and np.isnan(d["y"][1]) and np.isinf(d["y"][2])
    assert path.read_text().splitlines()[0] == "t,y"
    with raises_naming(ValueError, "a: 2", "b: 1"):
        io.write_csv_atomic(path, {"a": [1, 2], "b": [1]})


def test_text_and_json_writers_are_atomic(tmp_path):
    path = tmp_path / "x.json"
    io.write_json_atomic(path, {"a": np.float64(1.5), "b": np.arange(3), "c": float("nan"),
                                "d": {"e": np.int64(7)}, "f": tmp_path})
    assert json.loads(path.read_text()) == {"a": 1.5, "b": [0, 1, 2], "c": None, "d": {"e": 7},
                                            "f": str(tmp_path)}
    io.write_text_atomic(tmp_path / "x.txt", "héllo\n")
    assert (tmp_path / "x.txt").read_text(encoding="utf-8") == "héllo\n"
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600

    class Broken:
        def savefig(self, f, **kwargs):
            f.write(b"partial")
            raise RuntimeError("disk full")

    io.write_text_atomic(tmp_path / "fig.png", "old")
    with pytest.raises(RuntimeError):
        io.save_figure_atomic(Broken(), tmp_path / "fig.png")
    assert (tmp_path / "fig.png").read_text() == "old"  # untouched
    assert sorted(os.listdir(tmp_path)) == ["fig.png", "x.json", "x.txt"]  # no temp files left


def test_save_figure_atomic_png(tmp_path):
    fig = plots.time_histories(np.linspace(0, 1, 11), {"a": {"x": np.arange(11.0)}}, ["x"],
                               {"x": "m"}, title="t")
    io.save_figure_atomic(fig, tmp_path / "f.png")
    assert (tmp_path / "f.png").read_bytes()[:8] == PNG_MAGIC
    assert os.listdir(tmp_path) == ["f.png"]


def test_tables():
    rows = [{"name": "heave", "value": 0.123456789, "unit": "m/s^2"},
            {"name": "a|b", "value": 12, "unit": None}]
    md = io.markdown_table(rows, ["name", "value", "unit"], floatfmt=".3g")
    assert md.splitlines() == ["| name | value | unit |", "| --- | ---: | --- |",
                               "| heave | 0.123 | m/s^2 |", "| a\\|b | 12 |  |"]
    md = io.markdown_table([["x", 1.0]], {"k": "Key", "v": "Value"})
    assert md.splitlines()[0] == "| Key | Value |"
    text = io.format_table(rows, ["name", "value"], floatfmt=".4g")
    assert text.splitlines() == ["name    value", "-----  ------", "heave  0.1235",
                                 "a|b        12"]


# ------------------------------------------------------------------------------------ progress


class _Tty(_io.StringIO):
    def isatty(self):
        return True


def test_progress_non_tty_prints_about_every_ten_percent():
    buf = _io.StringIO()
    with Progress(100, "cases", unit="case", stream=buf) as p:
        for i in range(100):
            p.update(1, loss=0.5)
    lines = buf.getvalue().splitlines()
    assert "\r" not in buf.getvalue() and 10 <= len(lines) <= 12
    assert lines[-1].startswith("cases: 100% |") and "100/100 case [" in lines[-1]
    assert "case/s" in lines[-1] and "loss=0.5" in lines[-1] and "<" in lines[-1]


def test_progress_tty_and_disabled():
    tty = _Tty()
    with Progress(3, "x", stream=tty) as p:
        p.update(3)
    assert tty.getvalue().startswith("\r") and tty.getvalue().endswith("\n")
    assert "100%" in tty.getvalue()
    quiet = _io.StringIO()
    with Progress(3, stream=quiet, disable=True) as p:
        p.update(3)
    assert quiet.getvalue() == ""


def test_progress_skipped_work_is_left_out_of_the_rate(monkeypatch):
    now = [0.0]
    monkeypatch.setattr("jaxsusp._progress.time.perf_counter", lambda: now[0])
    p = Progress(100, "sweep", unit="vehicle-s", stream=_io.StringIO(), disable=True)
    p.skip(90)                                   # done by an earlier run: instantly
    now[0] = 10.0
    p.update(5)                                  # 5 units in 10 s now
    line = p.line()
    assert "95/100 vehicle-s [" in line and "0.5 vehicle-s/s" in line and "90 done before" in line
    assert "<00:10," in line                     # 5 units left at 0.5 per second


def test_sweep_table_shows_parameters_varied_in_later_rows():
    from jaxsusp.cli import sweep_table_columns

    base = dict(point=0, controller="passive", road_class="B", speed=15.0, layout="delayed", n=4,
                n_diverged=0, heave_acc_rms_mean=1.0)
    rows = [base, dict(base, point=1, layout="independent"),
            dict(base, point=2, controller="skyhook-ideal", ctrl_c_sky=2000.0, ctrl_u_max=3000.0),
            dict(base, point=3, controller="skyhook-ideal", ctrl_c_sky=5000.0, ctrl_u_max=3000.0)]
    cols = sweep_table_columns(rows)
    # c_sky and u_max are absent from the first rows (passive) and vary; the layout varies too
    assert cols[:5] == ["point", "controller", "ctrl_c_sky", "ctrl_u_max", "layout"]
    assert "layout" not in sweep_table_columns([r for r in rows if r["layout"] == "delayed"])


def test_stages():
    buf = _io.StringIO()
    with stages(["road", "rollout"], stream=buf) as st:
        st.next()
        st.next()
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("[1/2] road ...") and lines[0].endswith(" s")
    assert lines[1].startswith("[2/2] rollout ...")
    buf = _io.StringIO()
    assert list(stages(["a", "b", "c"], stream=buf)) == ["a", "b", "c"]
    assert buf.getvalue().count("\n") == 3


# --------------------------------------------------------------------------------------- plots


def test_plots_from_plain_arrays():
    t = np.linspace(0, 2, 201)
    fig = plots.time_histories(t, {"A": {"h": t, "r": -t}, "B": {"h": 2 * t}}, ["h", "r"],
                               ["m/s^2", "rad/s^2"], title="demo", warmup=0.5, window=None)
    axes = fig.get_axes()
    assert [ax.get_ylabel() for ax in axes] == ["h [m/s^2]", "r [rad/s^2]"]
    assert len(axes[0].get_lines()) == 2 and len(axes[1].get_lines()) == 1
    assert axes[-1].get_xlabel() == "time [s]"
    f = np.linspace(0, 50, 101)
    fig = plots.psd_comparison(f, {"A": np.exp(-f), "B": np.zeros_like(f)}, ylabel="P [x]")
    (ax,) = fig.get_axes()
    assert ax.get_yscale() == "log" and {"0-5 Hz", "10-20 Hz"} <= {t.get_text() for t in ax.texts}
    fig = plots.simulate_overview(t, np.zeros((201, 3)), np.zeros((201, 4)), np.zeros((201, 4)),
                                  np.zeros((201, 4)), warmup=0.5)
    assert len(fig.get_axes()) == 5  # 4 rows and the pitch/roll twin axis
    lagged = plots.simulate_overview(t, np.zeros((201, 3)), np.zeros((201, 4)), np.zeros((201, 4)),
                                     np.ones((201, 4)), command=2 * np.ones((201, 4)))
    force_ax = lagged.get_axes()[3]
    assert len(force_ax.get_lines()) == 9                     # 4 forces, 4 commands, the legend's key
    assert [tx.get_text() for tx in force_ax.get_legend().get_texts()] == ["FL", "FR", "RL", "RR", "command"]
    with raises_naming(ValueError, "command", "(200, 4)"):
        plots.simulate_overview(t, np.zeros((201, 3)), np.zeros((201, 4)), np.zeros((201, 4)),
                                np.zeros((201, 4)), command=np.zeros((200, 4)))
    fig = plots.comparison_panels(t, {"A": t, "B": -t}, ylabel="h [m]", reference="A", window=(0.5, 1.0))
    assert [ax.get_title(loc="left") for ax in fig.get_axes()] == ["A", "B"]
    assert len(fig.get_axes()[1].get_lines()) == 2 and fig.get_axes()[0].get_xlim() == (0.5, 1.0)
    with raises_naming(ValueError, "window", "(5.0, 6.0)"):
        plots.comparison_panels(t, {"A": t}, window=(5.0, 6.0))
    with raises_naming(ValueError, "u", "(201, 3)"):
        plots.simulate_overview(t, np.zeros((201, 3)), np.zeros((201, 4)), np.zeros((201, 4)),
                                np.zeros((201, 3)))


def test_loss_curves_label_the_log_axis_with_plain_numbers():
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    for train in (np.linspace(2.4, 1.8, 40), np.geomspace(30.0, 0.02, 40)):   # within a decade, and over three
        fig = plots.loss_curves(np.arange(1, 41), train, [(5, float(train[4])), (40, float(train[-1]))])
        FigureCanvasAgg(fig).draw()
        (ax,) = fig.get_axes()
        assert ax.get_yscale() == "log"
        labels = [t.get_text() for t in ax.get_yticklabels(which="both") if t.get_text()]
        assert labels, "no tick label at all"
        for text in labels:
            assert float(text) > 0 and "10^" not in text and "times" not in text, text


@pytest.mark.slow
def test_poles_prints_the_least_damped_pairs_and_writes_them(tmp_path, capsys):
    # the command's table and file; what the poles are (the article's PSMC's 6 unstable wheel-hop
    # poles near 12 Hz among them) is tests/test_analysis.py's, on the same analysis
    out = str(tmp_path / "poles")
    assert main(["poles", "--controller", "lqr", "--actuator-tau", "0.01", "--rows", "3", "--out", out]) == 0
    text = capsys.readouterr().out
    assert "22 poles, 0 unstable" in text and "frequency [Hz]" in text
    import csv
    with open(os.path.join(out, "poles.csv")) as f:
        rows = list(csv.DictReader(f))
    damping = [float(r["damping"]) for r in rows]
    assert len(rows) == 22 and damping == sorted(damping) and damping[0] > 0


@pytest.mark.parametrize("args, message", [
    (["--controller", "passive", "--actuator-tau", "0.01"], "argument --actuator-tau: applies to the active"),
    (["--controller", "psmc", "--rows", "0"], "argument --rows: 0 must be >= 1"),
    (["--controller", "psmc", "--control-dt", "0.0015"], "argument --control-dt: 0.0015 s must be a whole multiple (>= 1) of dt = 0.001 s"),
    (["--controller", "lqr", "--actuator-tau", "0.0005"], "argument --actuator-tau: VehicleParams.actuator_tau"),
])
def test_poles_refuses_bad_options_with_one_line(args, message, capsys):
    assert main(["poles"] + args) == 2
    assert message in capsys.readouterr().err
