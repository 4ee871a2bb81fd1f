"""Monte Carlo sweeps: definitions, determinism, resume after a kill, divergence, shards."""

import json
import glob
import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import sweep
from jaxsusp.config import ConfigError
from jaxsusp.engine.result import Metrics   # what the stand-ins of simulate_metrics return
from errors import raises_naming

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TINY = """
[sweep]
name = "tiny"
seed = 7
realisations = {n}
duration = {duration}
warmup = 0.5
precision = "float64"

[road]
classes = {classes}
speeds = [30.0, 15.0]

[[controller]]
kind = "passive"

[[controller]]
kind = "skyhook"
ideal = true
c_sky = 4000.0
"""


# the running tests share compiled programs: one per group (passive, skyhook) and padded chunk size
# (the rear wheels' road history, a static size, is the group's slowest car's in every chunk), so they
# run this 1 s sweep in chunks of 4 (6 elements per group: a full chunk and a padded one) where the
# chunk size is not what they vary
def write(tmp_path, name="tiny.toml", n=3, duration=1.0, classes='["C"]', extra="", speeds=None):
    path = tmp_path / name
    text = TINY.format(n=n, duration=duration, classes=classes)
    if speeds is not None:
        text = text.replace("speeds = [30.0, 15.0]", f"speeds = {speeds}")
    path.write_text(text + extra)
    return str(path)


def load_results(out):
    data = np.genfromtxt(os.path.join(out, "results.csv"), delimiter=",", names=True, dtype=None, encoding="utf-8")
    return data


# ------------------------------------------------------------------ definitions and their errors

@pytest.mark.parametrize("bad, names", [
    ("[sweep]\nname = 'x'\nrealisations = 2\nduration = 3.0\nspeedz = 3\n", ("x.toml:5", "sweep.speedz")),
    ("[sweep]\nrealisations = 'many'\nduration = 3.0\n", ("x.toml:2", "sweep.realisations", "'many'")),
    ("[sweep]\nrealisations = 2\nduration = 3.0\n[road]\nspeeds = [10.0, -5.0]\n",
     ("x.toml:5", "road.speeds", "-5.0")),
    ("[sweep]\nrealisations = 2\nduration = 3.0\n[road]\nclasses = ['Z']\n", ("x.toml:5", "road.classes", "Z")),
    ("[sweep]\nrealisations = 2\nduration = 3.0\n[[controller]]\nkind = 'fuzzy'\n",
     ("x.toml:5", "controller[0].kind", "'fuzzy'")),
    ("[sweep]\nrealisations = 2\nduration = 3.0\n[[controller]]\nkind = 'passive'\n[[controller]]\nkind = 'skyhook'\n"
     "c_sky = -3.0\n", ("x.toml:8", "controller[1].c_sky", "-3.0")),
    ("[sweep]\nrealisations = 2\nduration = 3.0\nmetrics = ['comfort']\n[[controller]]\nkind = 'passive'\n",
     ("x.toml:4", "sweep.metrics", "'comfort'")),
    ("[sweep]\nrealisations = 2\nduration = 3.0\ndt = 0.01\n[[controller]]\nkind = 'passive'\n",
     ("x.toml:4", "sweep.dt", "0.01")),
    ("[sweep]\nrealisations = 2\nduration = 3.0\n[vehicle]\nm = [1600.0, 0.0]\n[[controller]]\nkind = 'passive'\n",
     ("x.toml:5", "vehicle.m", "0.0")),
    ("[sweep]\nrealisations = 2\nduration = 3.0\n[vehicle]\nactuator_tau = [0.0, -0.01]\n[[controller]]\nkind = 'passive'\n",
     ("x.toml:5", "vehicle.actuator_tau", "-0.01")),
    ("[sweep]\nrealisations = 2\nduration = 3.0\n[vehicle]\narb_front = [0.0, -1.0]\n[[controller]]\nkind = 'passive'\n",
     ("x.toml:5", "vehicle.arb_front", "-1.0")),
    ("[sweep]\nrealisations = 2\nduration = 3.0\n[vehicle]\nactuator_tau = [0.0, 0.0005]\n[[controller]]\nkind = 'passive'\n",
     ("x.toml:5", "vehicle.actuator_tau", "0.0005")),
    ("[sweep]\nrealisations = 2\nduration = 3.0\n[[controller]]\nkind = 'psmc'\nk1 = [4.0, 4.0]\n",
     ("x.toml:6", "controller[0].k1", "[4.0, 4.0]")),
    ("[sweep\nrealisations = 2\n", ("x.toml:1",)),
])
def test_bad_definitions_name_key_and_line(tmp_path, bad, names):
    path = tmp_path / "x.toml"
    path.write_text(bad)
    with raises_naming(ConfigError, *names):
        sweep.load_definition(str(path))


HEAD = "[sweep]\nrealisations = 2\nduration = {duration}\nwarmup = {warmup}\n"
PASSIVE = "[[controller]]\nkind = 'passive'\n"
PSMC = "[[controller]]\nkind = 'passive'\n[[controller]]\nkind = 'psmc'\n"


def _raises(tmp_path, text, *names):
    path = tmp_path / "x.toml"
    path.write_text(text)
    with raises_naming(ConfigError, *names):
        sweep.load_definition(str(path))
    return str(path)


@pytest.mark.parametrize("body, names", [
    ("control_dt = 0.0015\n" + PASSIVE, ("x.toml:5", "sweep.control_dt", "0.0015")),
    ("control_dt = 0.003\n" + PASSIVE, ("x.toml:5", "sweep.control_dt", "0.003", "duration")),
    ("control_dt = 0.003\nchunk_steps = 500\n" + PASSIVE, ("x.toml:6", "sweep.chunk_steps", "500", "3 steps")),
])
def test_time_grid_errors_name_key_and_line(tmp_path, body, names):
    duration = 1.5 if "chunk_steps" in body else 1.0
    _raises(tmp_path, HEAD.format(duration=duration, warmup=0.2) + body, *names)


def test_default_chunk_steps_and_warmup_without_samples_are_refused_before_running(tmp_path):
    # 1.2 s = 1200 steps divides into control periods of 3, the default 1000-step road chunk does not
    _raises(tmp_path, HEAD.format(duration=1.2, warmup=0.2) + "control_dt = 0.003\n" + PASSIVE,
            "x.toml:5", "sweep.control_dt", "chunk_steps", "1000", "3 steps")
    path = _raises(tmp_path, HEAD.format(duration=1.0, warmup=0.9996) + PASSIVE,
                   "x.toml:4", "sweep.warmup", "0.9996")
    with pytest.raises(ConfigError):   # run_sweep refuses it before writing anything
        sweep.run_sweep(path, str(tmp_path / "o"), progress=False)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("bands, names", [
    ([[20.0, 10.0]], ("band 0", "[20.0, 10.0]")),
    ([[0.0, 5.0], [10.0, 600.0]], ("band 1", "[10.0, 600.0]", "500 Hz")),      # fs/2 bounds f_hi
    ([[True, 5.0]], ("band 0", "[True, 5.0]")),
    ([5.0], ("band 0", "5.0")),
])
def test_sweep_bands_get_the_check_and_words_of_simulate_metrics(tmp_path, bands, names):
    toml = repr(bands).replace("True", "true")
    _raises(tmp_path, HEAD.format(duration=1.0, warmup=0.2) + f"bands = {toml}\n" + PASSIVE,
            "x.toml:5", "sweep.bands", *names)
    with raises_naming(ValueError, *names):
        js.simulate_metrics(js.VehicleParams.paper(), js.controllers.passive(), jnp.zeros((11, 4)), 1e-3,
                            bands=bands)


@pytest.mark.parametrize("line, names", [
    ("eta = [-1.0, -1.0, -1.0]", ("x.toml:9", "controller[1].eta", "[-1.0, -1.0, -1.0]")),
    ("eta = [nan, 0.1, 0.1]", ("x.toml:9", "controller[1].eta", "element 0", "nan")),
    ("k1 = ['a', 'b', 'c']", ("x.toml:9", "controller[1].k1", "element 0", "'a'")),
    ("k1 = [[1.0, 2.0, 3.0], 4.0]", ("x.toml:9", "controller[1].k1", "[[1.0, 2.0, 3.0], 4.0]")),
    ("k1 = [true, true, true]", ("x.toml:9", "controller[1].k1", "element 0", "True")),
    ("k1 = [[4.0, 4.0, 4.0], [4, 4, 4]]", ("x.toml:9", "controller[1].k1", "[4.0, 4.0, 4.0]")),
    ("T = nan", ("x.toml:9", "controller[1].T", "nan")),
])
def test_psmc_parameters_are_checked_element_by_element(tmp_path, line, names):
    _raises(tmp_path, HEAD.format(duration=1.0, warmup=0.2) + PSMC + line + "\n", *names)


def test_psmc_zero_eta_is_valid_and_every_configuration_is_validated(tmp_path, monkeypatch):
    path = tmp_path / "ok.toml"
    path.write_text(HEAD.format(duration=1.0, warmup=0.2) + PSMC + "eta = [0.0, 0.0, 0.0]\n")
    assert len(sweep.load_definition(str(path)).points) == 2
    # a range check only the controller itself makes is reported at the table, before running
    from jaxsusp.controllers.psmc import PSMC as Cls

    def strict(self):
        raise ValueError("psmc.eta = 0 is out of range; allowed: finite and > 0")
    monkeypatch.setattr(Cls, "validate", strict)
    with raises_naming(ConfigError, "ok.toml:9", "controller[1].eta", "psmc.eta = 0"):   # the check's own message
        sweep.load_definition(str(path))


@pytest.mark.parametrize("label", ["passive, stock", 'say \\"hi\\"', "two\\nlines"])
def test_label_with_csv_characters_is_refused(tmp_path, label):
    _raises(tmp_path, HEAD.format(duration=1.0, warmup=0.2) + PASSIVE + f'label = "{label}"\n',
            "x.toml:7", "controller[0].label")


@pytest.mark.parametrize("text, names", [
    ("[road]\nspeeds = [20.0, 20]\n", ("x.toml:8", "road.speeds", "20.0")),
    ("[road]\nclasses = ['C', 'c']\n", ("x.toml:8", "road.classes", "0.000256")),    # the one Gd(n0) of both
    ("[road]\nclasses = ['C', 256e-6]\n", ("x.toml:8", "road.classes")),
    ("[vehicle]\nm = [1600.0, 1600.0]\n", ("x.toml:8", "vehicle.m", "1600.0")),
    ("metrics = ['heave_acc_rms', 'heave_acc_rms']\n", ("x.toml:5", "sweep.metrics", "'heave_acc_rms'")),
    ("bands = [[0.0, 5.0], [0, 5]]\n", ("x.toml:5", "sweep.bands", "[0, 5]")),
    ("[[controller]]\nkind = 'passive'\n", ("x.toml:7", "controller[1]", "controller[0]")),
])
def test_repeated_grid_values_are_refused(tmp_path, text, names):
    head = HEAD.format(duration=1.0, warmup=0.2)
    text = head + text + PASSIVE if text.startswith(("metrics", "bands")) else head + PASSIVE + text
    _raises(tmp_path, text, *names)


def test_road_class_letters_are_upper_case(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(HEAD.format(duration=1.0, warmup=0.2) + "[road]\nclasses = ['c', 'b ']\n" + PASSIVE)
    assert [p.road_class for p in sweep.load_definition(str(path)).points] == ["C", "B"]


def test_empty_metrics_list_is_refused(tmp_path):
    _raises(tmp_path, HEAD.format(duration=1.0, warmup=0.2) + "metrics = []\n" + PASSIVE,
            "x.toml:5", "sweep.metrics")


def test_vector_values_are_written_to_round_trip(tmp_path):
    path = tmp_path / "v.toml"
    path.write_text(HEAD.format(duration=1.0, warmup=0.2) + PSMC
                    + "eta = [[0.1000001, 0.1, 0.2], [0.1000002, 0.1, 0.2], [4.0, 1e-7, 0.0]]\n")
    cols = [p.columns()["ctrl_eta"] for p in sweep.load_definition(str(path)).points if p.kind == "psmc"]
    assert cols == ["0.1000001;0.1;0.2", "0.1000002;0.1;0.2", "4;1e-07;0"]


def test_shipped_definitions_load():
    names = sorted(os.path.basename(f) for f in glob.glob(os.path.join(ROOT, "sweeps", "*.toml")))
    assert {"smoke.toml", "article_grid.toml", "actuator_lag.toml"} <= set(names)
    for name in names:
        d = sweep.load_definition(os.path.join(ROOT, "sweeps", name))
        assert d.points
    lag = sweep.load_definition(os.path.join(ROOT, "sweeps", "actuator_lag.toml"))
    assert sorted({dict(p.vehicle)["actuator_tau"] for p in lag.points}) == [0.0, 0.005, 0.01, 0.02, 0.04]
    psmc = {p.controller: sweep._controller(p, sweep._vehicle(p.vehicle)) for p in lag.points
            if p.kind == "psmc" and dict(p.vehicle)["actuator_tau"] == 0.02}
    assert float(psmc["psmc-article"].model.actuator_tau) == 0.0 and float(psmc["psmc-lag-aware"].model.actuator_tau) == 0.02
    grid = sweep.load_definition(os.path.join(ROOT, "sweeps", "article_grid.toml"))
    assert len(grid.points) == 4 * 4 * 4 and grid.realisations == 500
    assert {p.controller for p in grid.points} == {"passive", "skyhook-ideal", "psmc", "lqr"}


def test_grid_expansion_of_lists_and_vectors(tmp_path):
    path = write(tmp_path, extra=textwrap.dedent("""
        [vehicle]
        m = [1280.0, 1920.0]
        arb_rear = [0.0, 8000.0]
        [[controller]]
        kind = "psmc"
        k1 = [[4.0, 4.0, 4.0], [8.0, 8.0, 8.0]]
        R = [1e-6, 1e-6, 1e-6, 1e-6]
    """))
    d = sweep.load_definition(path)
    # (passive + skyhook + 2 psmc) x 1 class x 2 speeds x 2 masses x 2 rear anti-roll bars
    assert len(d.points) == 4 * 2 * 2 * 2
    psmc = [p for p in d.points if p.kind == "psmc"]
    assert {tuple(dict(p.ctrl_params)["k1"]) for p in psmc} == {(4.0,) * 3, (8.0,) * 3}
    # the plant's bar is in the design model of its point's controller
    p = next(p for p in psmc if dict(p.vehicle)["arb_rear"] == 8000.0)
    car = sweep._vehicle(p.vehicle)
    assert float(car.arb_rear) == float(sweep._controller(p, car).model.arb_rear) == 8000.0


PREVIEW = """
[[controller]]
kind = "preview_lqr"
lookahead = 5.0
"""


def test_a_preview_lqr_is_designed_for_each_speed_and_the_control_period(tmp_path):
    path = write(tmp_path, extra=PREVIEW + "[vehicle]\na = [1.2, 1.4]\n")
    d = sweep.load_definition(path)
    pts = [p for p in d.points if p.kind == "preview_lqr"]
    assert len(pts) == 4 and all(dict(p.ctrl_params)["dt"] == 1e-3 for p in pts)
    # its horizons are static sizes: a speed or a wheelbase of its own is a group (a program) of its own
    assert len({p.group() for p in pts}) == 4
    for p in pts:
        ctrl = sweep._controller(p, sweep._vehicle(p.vehicle))
        assert float(ctrl.speed) == p.speed and ctrl.preview.lookahead == 5.0 and ctrl.preview.wheelbase
    with raises_naming(ConfigError, "tiny.toml", "controller[2]", "independent"):
        sweep.load_definition(_with_layouts(write(tmp_path, extra=PREVIEW)))
    d = sweep.load_definition(_with_layouts(write(tmp_path, extra=PREVIEW + "wheelbase = false\n")))
    assert {p.layout for p in d.points if p.kind == "preview_lqr"} == {"delayed", "independent"}


def _with_layouts(path):
    """The sweep file at ``path`` with both wheel layouts; its path."""
    with open(path) as f:
        text = f.read()
    with open(path, "w") as f:
        f.write(text.replace("speeds = [30.0, 15.0]", "speeds = [30.0, 15.0]\nlayouts = ['delayed', 'independent']"))
    return path


@pytest.mark.slow
def test_a_preview_lqr_sweep_runs_and_previews_better_than_lqr(tmp_path):
    path = write(tmp_path, n=2, extra="[[controller]]\nkind = 'lqr'\n" + PREVIEW, speeds="[20.0]")
    rows = {r["controller"]: r for r in sweep.run_sweep(path, str(tmp_path / "o"), progress=False)}
    assert rows["preview_lqr"]["n"] == 2 and rows["preview_lqr"]["n_diverged"] == 0
    assert rows["preview_lqr"]["heave_acc_wk_rms_mean"] < rows["lqr"]["heave_acc_wk_rms_mean"]


# ------------------------------------------------------------------ running

@pytest.mark.slow
def test_results_do_not_depend_on_chunk_size_and_are_complete(tmp_path):
    path = write(tmp_path)
    a = sweep.run_sweep(path, str(tmp_path / "a"), chunk_size=4, progress=False)
    b = sweep.run_sweep(path, str(tmp_path / "b"), chunk_size=6, progress=False)
    ra, rb = load_results(str(tmp_path / "a")), load_results(str(tmp_path / "b"))
    assert ra.shape == (2 * 2 * 3,)
    for name in ("heave_acc_rms", "tyre_load_ratio", "heave_acc_wk_rms"):
        np.testing.assert_allclose(ra[name], rb[name], rtol=1e-12)
    assert [r["n"] for r in a] == [3] * 4
    assert {r["engine"] for r in a} == {"native"}       # passive and skyhook: the kernel's
    for ra_row, rb_row in zip(a, b):   # equal up to the vector code's rounding at other batch sizes
        assert ra_row.keys() == rb_row.keys()
        for k, v in ra_row.items():
            if isinstance(v, float):
                np.testing.assert_allclose(v, rb_row[k], rtol=1e-11, atol=1e-15, err_msg=k)
            else:
                assert v == rb_row[k], k
    # common random numbers: realisation r is the same road for every grid point, so the
    # skyhook-minus-passive difference is far tighter than either metric
    pas = ra["heave_acc_rms"][ra["controller"] == "passive"]
    sky = ra["heave_acc_rms"][ra["controller"] == "skyhook-ideal"]
    assert np.all(sky < pas)
    for name in ("summary.csv", "diverged.csv", "sweep.toml", "versions.json", "manifest.json"):
        assert os.path.exists(tmp_path / "a" / name)


@pytest.mark.slow
def test_results_do_not_depend_on_device_count(tmp_path):
    path = write(tmp_path)
    code = ("import jax, sys; jax.config.update('jax_enable_x64', True); "
            "from jaxsusp import sweep; assert jax.device_count() == int(sys.argv[3]); "
            "sweep.run_sweep(sys.argv[1], sys.argv[2], chunk_size=4, progress=False)")
    for n in (1, 4):
        if jax.device_count() == n:     # this process (its compiled programs are the other tests')
            sweep.run_sweep(path, str(tmp_path / f"d{n}"), chunk_size=4, progress=False)
            continue
        env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}")
        subprocess.run([sys.executable, "-c", code, path, str(tmp_path / f"d{n}"), str(n)], check=True,
                       env=env, timeout=600)
    r1, r4 = load_results(str(tmp_path / "d1")), load_results(str(tmp_path / "d4"))
    for name in ("heave_acc_rms", "roll_acc_peak", "tyre_load_ratio"):
        np.testing.assert_allclose(r1[name], r4[name], rtol=1e-12)


@pytest.mark.slow
def test_killed_sweep_resumes_to_identical_results(tmp_path):
    path = write(tmp_path, n=16, speeds="[15.0]")      # 2 groups x 16 elements: 8 chunks of 4
    ref = str(tmp_path / "ref")
    sweep.run_sweep(path, ref, chunk_size=4, progress=False)
    out = str(tmp_path / "killed")
    cmd = [sys.executable, "-m", "jaxsusp", "sweep", path, "--out", out, "--chunk-size", "4", "--quiet"]
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    chunks = os.path.join(out, "chunks")
    deadline = time.time() + 300
    while time.time() < deadline:
        done = [f for f in os.listdir(chunks) if f.endswith(".npz")] if os.path.isdir(chunks) else []
        if len(done) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = [f for f in os.listdir(chunks) if f.endswith(".npz")]
    assert 2 <= len(done) < 8, "the sweep must be killed part way"
    assert not os.path.exists(os.path.join(out, "results.csv"))
    subprocess.run(cmd, env=env, check=True, timeout=600)
    a, b = load_results(ref), load_results(out)
    for name in a.dtype.names:
        if a.dtype[name].kind == "f":
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        else:
            assert np.all(a[name] == b[name]), name


@pytest.mark.slow
def test_diverged_elements_are_flagged_and_excluded(tmp_path):
    # Gd(n0) = 5 m^3: a road no car survives (deflections beyond a metre)
    path = write(tmp_path, classes='["C", 5.0]', n=2)
    rows = sweep.run_sweep(path, str(tmp_path / "o"), chunk_size=4, progress=False)
    by = {(r["controller"], r["road_class"], r["speed"]): r for r in rows}
    assert by[("passive", "C", 15.0)]["n_diverged"] == 0
    wild = by[("passive", "5.0", 15.0)]
    assert wild["n_diverged"] == 2 and wild["n"] == 0 and np.isnan(wild["heave_acc_rms_mean"])
    bad = np.genfromtxt(os.path.join(tmp_path, "o", "diverged.csv"), delimiter=",", names=True, dtype=None,
                        encoding="utf-8")
    assert bad.size >= 2 and set(bad["gd_n0"]) == {5.0}
    assert set(bad["seed"]) == {7} and all(len(str(k)) == 16 for k in bad["key_data"])


@pytest.mark.slow
def test_tyre_liftoff_is_a_vehicle_grid_axis(tmp_path):
    """[vehicle] tyre_liftoff = [false, true]: its own group of chunks; each point equals the
    library's rollout of that car (class E at 15 m/s throws the wheels of the Skyhook car)."""
    # 4 realisations: the stock car's chunk is the program of the other tests' skyhook group
    text = (TINY.format(n=4, duration=1.0, classes='["E"]').replace("speeds = [30.0, 15.0]", "speeds = [15.0]")
            .replace('[[controller]]\nkind = "passive"\n\n', "") + "\n[vehicle]\ntyre_liftoff = [false, true]\n")
    (tmp_path / "lift.toml").write_text(text)
    path = str(tmp_path / "lift.toml")
    defn = sweep.load_definition(path)
    assert len(defn.points) == 2 and len(sweep._groups(defn)) == 2
    sweep.run_sweep(path, str(tmp_path / "o"), progress=False)
    res = load_results(str(tmp_path / "o"))
    sel = (res["controller"] == "skyhook-ideal") & (res["speed"] == 15.0)
    lift = {str(v): res["tyre_liftoff_fraction"][sel & (res["vehicle_tyre_liftoff"] == v)] for v in (False, True)}
    assert np.all(lift["True"] > 0.01)
    car = js.VehicleParams.paper().replace(tyre_liftoff=True)
    keys = jax.vmap(lambda r: jax.random.fold_in(jax.random.PRNGKey(7), r))(jnp.arange(4))
    stream = js.road.iso8608_stream(keys, "E", jnp.full(4, 15.0), 1.0, 1e-3)
    direct = js.simulate_metrics(car, js.controllers.skyhook(4000.0, ideal=True), stream, 1e-3, warmup=0.5,
                                 chunk_steps=1000)
    one_sided = sel & (res["vehicle_tyre_liftoff"] == True)  # noqa: E712
    np.testing.assert_allclose(res["heave_acc_rms"][one_sided], direct["heave_acc_rms"], rtol=1e-9)


@pytest.mark.slow
def test_shards_then_assembly_equal_a_single_run(tmp_path):
    path = write(tmp_path)
    single = sweep.run_sweep(path, str(tmp_path / "one"), chunk_size=4, progress=False)
    out = str(tmp_path / "shards")
    assert sweep.run_sweep(path, out, chunk_size=4, shard=(0, 2), progress=False) is None
    rows = sweep.run_sweep(path, out, chunk_size=4, shard=(1, 2), progress=False)
    assert rows == single


def test_changed_definition_is_not_mixed_in(tmp_path):
    path = write(tmp_path)
    out = str(tmp_path / "o")
    sweep.run_sweep(path, out, chunk_size=4, progress=False)
    changed = write(tmp_path, n=4)
    with raises_naming(ValueError, out, "digest", "--out"):
        sweep.run_sweep(changed, out, chunk_size=4, progress=False)
    with raises_naming(ValueError, out, "--chunk-size 4"):
        sweep.run_sweep(path, out, chunk_size=2, progress=False)


def test_manifest_conflict_says_what_differs():
    new = dict(digest="abc", chunk_size=16, plan="p16")
    assert sweep._manifest_conflict(dict(digest="abc", chunk_size=16, plan="p16"), new) is None
    assert "different sweep definition" in sweep._manifest_conflict(dict(digest="x", chunk_size=16, plan="q"), new)
    only = sweep._manifest_conflict(dict(digest="abc", chunk_size=8, plan="p8"), new)
    assert "chunk size 8" in only and "definition" not in only


def _fake_chunk(calls):
    """A stand-in for _run_chunk (no compile): records the padded size, returns plausible arrays."""
    def run(defn, elements, pad_to, history, group):
        calls.append((len(elements), pad_to))
        n = len(elements)
        return dict(heave_acc_rms=np.ones(n), diverged=np.zeros(n), diverged_step=-np.ones(n, int),
                    point=np.array([p.index for p, _ in elements]), realisation=np.array([r for _, r in elements]))
    return run


def test_every_chunk_of_a_group_has_the_same_road_history(tmp_path, monkeypatch):
    """The rear wheels' road history is a static size of the rollout: every chunk of a group gets
    the group's slowest car's (one compiled program per group and chunk size, whatever speeds a
    chunk holds), never less than its own cars need. The rollout is a stand-in (no compile)."""
    seen = []

    def fake(car, ctrl, stream, dt, **kw):
        stream.validate()                      # history >= what this chunk's own cars need
        seen.append((type(ctrl.inner).__name__, stream.history, sorted(set(np.asarray(stream.speed).tolist()))))
        B = stream.gd.shape[0]
        return Metrics(dict(heave_acc_rms=np.ones(B), diverged=np.zeros(B, int), diverged_step=-np.ones(B, int)))

    monkeypatch.setattr(sweep, "simulate_metrics", fake)
    # 2 groups x 3 speeds x 3 realisations in chunks of 4: chunks at 10, 10-20, 20-30, 30 m/s
    path = write(tmp_path, speeds="[10.0, 20.0, 30.0]", extra="\n[vehicle]\na = [1.2, 1.5]\n")
    sweep.run_sweep(path, str(tmp_path / "o"), chunk_size=4, progress=False)
    assert len(seen) == 2 * 5 and {tuple(s) for *_, s in seen} >= {(10.0,), (10.0, 20.0), (30.0,)}
    slowest = js.road.stream_history(10.0, js.VehicleParams.paper().replace(a=1.5).a
                                     + js.VehicleParams.paper().b, 1e-3)
    for kind in ("Passive", "Skyhook"):
        assert {h for k, h, _ in seen if k == kind} == {slowest}
    assert slowest > js.road.stream_history(30.0, 3.1, 1e-3)


def test_passive_car_is_simulated_once_for_every_actuator_lag(tmp_path, monkeypatch):
    """[vehicle] actuator_tau = [...]: the passive car (no force, so no lag) is simulated at the first
    tau only and its rows copied to the others; every row is still there, the active controller's
    computed at every tau. The rollout is a stand-in (no compile) whose metrics tell the elements
    apart; a resume of a directory planned without the copies is refused."""
    calls = []

    def fake(car, ctrl, stream, dt, **kw):
        tau, key = np.asarray(car.actuator_tau, float).ravel(), np.asarray(stream.keys)[0].astype(float)
        calls.append((type(ctrl.inner).__name__, sorted(set(tau.tolist()))))
        B = stream.gd.shape[0]
        m, v = np.asarray(car.m, float).ravel(), np.asarray(stream.speed, float)
        return Metrics(dict(heave_acc_rms=key + 1e3 * tau + m + 10 * v, tyre_load_ratio=v + tau,
                            diverged=np.zeros(B, int), diverged_step=-np.ones(B, int)))

    monkeypatch.setattr(sweep, "simulate_metrics", fake)
    extra = "\n[vehicle]\nactuator_tau = [0.0, 0.01, 0.02]\nm = [1280.0, 1600.0]\n"
    path = write(tmp_path, extra=extra)                  # 2 speeds x 3 tau x 2 masses x 3 realisations
    defn = sweep.load_definition(path)
    copies = sweep._copies(defn)
    assert len(copies) == 2 * 2 * 2 and all(defn.points[i].kind == "passive" for i in copies)
    out = str(tmp_path / "o")
    rows = sweep.run_sweep(path, out, chunk_size=4, progress=False)
    assert sum(1 for k, _ in calls if k == "Passive") == 3 and {t for k, ts in calls if k == "Passive"
                                                                 for t in ts} == {0.0}   # 12 elements
    assert {t for k, ts in calls if k == "Skyhook" for t in ts} == {0.0, 0.01, 0.02}
    res = load_results(out)
    assert res.shape == (2 * 12 * 3,) and len(rows) == 24
    first = (res["vehicle_actuator_tau"] == 0.0) & (res["controller"] == "passive")
    assert np.unique(res["heave_acc_rms"][first]).size == 12            # the stand-in tells elements apart
    assert sorted(zip(res["point"], res["realisation"])) == [(i, r) for i in range(24) for r in range(3)]
    for ctrl, copied in (("passive", True), ("skyhook-ideal", False)):
        sel = res["controller"] == ctrl
        for name in ("heave_acc_rms", "tyre_load_ratio"):
            at = {t: res[name][sel & (res["vehicle_actuator_tau"] == t)] for t in (0.0, 0.01, 0.02)}
            assert at[0.0].size == 12
            assert [np.array_equal(at[0.0], at[t]) for t in (0.01, 0.02)] == [copied] * 2, (ctrl, name)
    summary = {(r["controller"], r["speed"], r["vehicle_m"], r["vehicle_actuator_tau"]): r for r in rows}
    for (c, v, m, t), r in summary.items():
        if c == "passive":
            base = summary[(c, v, m, 0.0)]
            assert {k: x for k, x in r.items() if k not in ("point", "config", "vehicle_actuator_tau")} == \
                   {k: x for k, x in base.items() if k not in ("point", "config", "vehicle_actuator_tau")}
    # a directory of the same sweep planned without the copies (an earlier version) is not mixed in
    with open(os.path.join(out, "manifest.json")) as f:
        manifest = json.load(f)
    assert manifest["copied_points"] == 8
    del manifest["copied_points"]
    with open(os.path.join(out, "manifest.json"), "w") as f:
        json.dump(manifest, f)
    with raises_naming(ValueError, out, "actuator_tau", "8", "--out"):
        sweep.run_sweep(path, out, chunk_size=4, progress=False)


@pytest.mark.slow
def test_passive_car_is_the_same_at_every_actuator_lag():
    """What the copies rest on: the passive car's metrics do not depend on actuator_tau, bitwise
    (compared at the same batch positions: the vector code's rounding differs between positions,
    measured 1e-13 relative in heave_acc_wk_rms for one car at three positions)."""
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    q = jnp.stack([js.road.iso8608(k, "C", 20.0, 0.4, 1e-3) for k in keys])
    ideal, lag = (js.simulate_metrics(js.VehicleParams.paper().replace(actuator_tau=jnp.array(t)),
                                      js.controllers.passive(), q, 1e-3, warmup=0.1)
                  for t in ([0.0, 0.0, 0.0], [0.0, 0.005, 0.04]))
    for name in ideal:
        assert np.array_equal(np.asarray(ideal[name]), np.asarray(lag[name]), equal_nan=True), name


def test_chunks_are_not_padded_beyond_their_group(tmp_path, monkeypatch):
    # passive: 2 points x 2 realisations; skyhook c_sky = [a, b]: 4 points; default (memory) chunk size
    path = tmp_path / "g.toml"
    path.write_text(TINY.format(n=2, duration=1.0, classes='["C"]').replace("c_sky = 4000.0", "c_sky = [2000.0, 5000.0]"))
    calls = []
    monkeypatch.setattr(sweep, "_run_chunk", _fake_chunk(calls))
    monkeypatch.setattr(sweep.jax, "local_device_count", lambda: 3)
    out = str(tmp_path / "o")
    rows = sweep.run_sweep(str(path), out, progress=False)
    assert len(rows) == 6 and calls == [(4, 6), (8, 9)]    # padded to whole shards, not to the chunk size
    assert sweep._Plan(sweep.load_definition(str(path)), 8192).chunk_size == 8
    with open(os.path.join(out, "manifest.json")) as f:
        assert json.load(f)["chunk_size"] == 8
    # a resume with the same code (the same default chunk size) is accepted, also with an explicit
    # one that cuts the same chunks
    os.remove(os.path.join(out, "chunks", "g001-e000000000-000000008.npz"))
    assert sweep.run_sweep(str(path), out, chunk_size=64, progress=False) == rows
    assert calls[2:] == [(8, 9)]


def test_manifest_is_replaced_while_no_chunk_is_finished(tmp_path, monkeypatch):
    path = write(tmp_path, n=1, duration=1.0)
    out = tmp_path / "o"
    (out / "chunks").mkdir(parents=True)
    (out / "manifest.json").write_text(json.dumps(dict(digest="0123456789abcdef", chunk_size=2)))
    monkeypatch.setattr(sweep, "_run_chunk", _fake_chunk([]))
    assert sweep.run_sweep(path, str(out), chunk_size=1, progress=False)
    assert json.loads((out / "manifest.json").read_text())["digest"] == sweep.load_definition(path).digest


def test_resumed_progress_rate_counts_only_new_work(tmp_path, monkeypatch, capsys):
    path = write(tmp_path, n=2, duration=1.0)
    out = str(tmp_path / "o")
    monkeypatch.setattr(sweep, "_run_chunk", _fake_chunk([]))
    sweep.run_sweep(path, out, chunk_size=1, progress=False)
    os.remove(os.path.join(out, "chunks", "g001-e000000003-000000004.npz"))
    capsys.readouterr()
    sweep.run_sweep(path, out, chunk_size=1, progress=True)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "8/8" in last and "7 done before" in last and "resumed" not in last


@pytest.mark.slow
def test_float64_sweep_needs_x64(tmp_path):
    # in a fresh interpreter with JAX's default 32-bit mode: turning x64 off and on again inside
    # the test process would change global state under every later test
    path = write(tmp_path, n=1, duration=1.0)
    code = ("import sys; from jaxsusp import sweep\n"
            "try:\n    sweep.run_sweep(sys.argv[1], sys.argv[2], progress=False)\n"
            "except ValueError as e:\n    print(e)\n")
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    out = subprocess.run([sys.executable, "-c", code, path, str(tmp_path / "o")], capture_output=True, text=True,
                         env=env, timeout=300)
    assert "precision = 'float64' needs 64-bit JAX: call jax.config" in out.stdout, out.stdout + out.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_save_traces(tmp_path):
    path = write(tmp_path, n=2, duration=1.0)
    out = str(tmp_path / "o")
    sweep.run_sweep(path, out, chunk_size=4, save_traces=1, progress=False)
    with np.load(os.path.join(out, "traces", "point00000.npz"), allow_pickle=False) as z:
        assert z["x"].shape == (1, 1001, 14) and z["body_accel"].shape == (1, 1001, 3)
        # the trace is the same rollout as the sweep's first realisation
        rms = float(np.sqrt(np.mean(z["body_accel"][0, 500:, 0] ** 2)))
    r = load_results(out)
    # the trace runs on the XLA engine, the sweep's metrics on the native kernel, which draws the road
    # itself (the same bits, the normals to float32 rounding): ~1e-9 apart in float64
    np.testing.assert_allclose(rms, r["heave_acc_rms"][(r["point"] == 0) & (r["realisation"] == 0)][0], rtol=1e-6)


@pytest.mark.slow
def test_design_models_script_prints_its_table(monkeypatch, capsys):
    import runpy
    script = os.path.join(os.path.dirname(__file__), "..", "sweeps", "design_models.py")
    # in this process (no second JAX start; float64 is on here as the script asks)
    monkeypatch.setattr("sys.argv", [script, "--roads", "2", "--duration", "3", "--iterations", "1"])
    runpy.run_path(script, run_name="__main__")
    out = capsys.readouterr().out
    rows = [line.split("|")[1:-1] for line in out.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert [(r[0].strip(), r[1].strip().split("(")[0]) for r in rows] == [
        ("passive", "-"), ("lqr", "linear"), ("lqr", "equivalent_linear"), ("psmc", "linear"), ("psmc", "equivalent_linear")]
    assert [float(r[2]) for r in rows][0] == 1.0 and all(0.0 < float(r[2]) < 3.0 for r in rows)


# ------------------------------------------------------------- tuned controllers in a sweep


def _tune_tiny(tmp_path, family, names, name):
    """A finished one-step `jaxsusp tune` run of ``family`` tuning ``names``: its --out directory."""
    from jaxsusp import tune
    recipe = tmp_path / f"{name}.toml"
    table = "[controller]\nc_sky = 3000.0\nideal = false\nu_max = 3000.0\n" if family == "skyhook" else ""
    recipe.write_text(f"[tune]\nname = '{name}'\nfamily = '{family}'\nparameters = {list(names)!r}\nsteps = 1\n"
                      f"learning_rate = 0.3\neval_every = 1\nmode = 'reverse'\n{table}[roads]\nspeeds = [20.0]\n"
                      f"duration = 1.6\nwarmup = 0.5\nbatch = 2\nvalidation = 2\n")
    out = tmp_path / "runs" / name
    tune.run_recipe(str(recipe), str(out), progress=False)
    with open(out / "tuned_parameters.json") as f:
        return str(out), json.load(f)["tuned"]


SWEEP_HEAD = ("[sweep]\nname = 'with-tuned'\nseed = 3\nrealisations = 2\nduration = 1.0\nwarmup = 0.5\n"
              "precision = 'float64'\n[road]\nclasses = ['C']\nspeeds = [20.0]\n")


@pytest.mark.slow
def test_a_tuned_run_sweeps_as_the_controller_and_car_it_tuned(tmp_path):
    sky, sky_tuned = _tune_tiny(tmp_path, "skyhook", ("c_sky",), "sky")
    damper, damper_tuned = _tune_tiny(tmp_path, "passive", ("vehicle.c1",), "damper")
    assert sky_tuned["c_sky"] != 3000.0 and damper_tuned["vehicle.c1"] != float(js.VehicleParams.paper().c1)
    path = tmp_path / "s.toml"
    path.write_text(SWEEP_HEAD + f"[[controller]]\nkind = 'tuned'\nrun = [{sky!r}, {damper!r}]\n"
                    f"[[controller]]\nkind = 'skyhook'\nc_sky = {sky_tuned['c_sky']!r}\nideal = false\nu_max = 3000.0\n")
    defn = sweep.load_definition(str(path))
    assert [p.controller for p in defn.points] == ["sky", "damper", "skyhook"]       # labels: the run's name
    assert dict(defn.points[1].vehicle) == {"c1": damper_tuned["vehicle.c1"]}        # the tuned damper is the plant's
    sweep.run_sweep(str(path), str(tmp_path / "o"), progress=False)
    r = load_results(str(tmp_path / "o"))
    # the tuned Skyhook is the Skyhook with the tuned c_sky, road for road
    for k in ("heave_acc_wk_rms", "tyre_load_ratio", "susp_defl_peak", "force_rms"):
        np.testing.assert_allclose(r[k][r["controller"] == "sky"], r[k][r["controller"] == "skyhook"], rtol=1e-12)
    # the tuned passive damper is the passive car with that c1 (another sweep, the same roads)
    other = tmp_path / "p.toml"
    other.write_text(SWEEP_HEAD + f"[vehicle]\nc1 = {damper_tuned['vehicle.c1']!r}\n[[controller]]\nkind = 'passive'\n")
    sweep.run_sweep(str(other), str(tmp_path / "p"), progress=False)
    p = load_results(str(tmp_path / "p"))
    np.testing.assert_allclose(r["heave_acc_wk_rms"][r["controller"] == "damper"], p["heave_acc_wk_rms"], rtol=1e-12)
    assert np.all(r["vehicle_c1"][r["controller"] == "damper"] == damper_tuned["vehicle.c1"])
    # tuned again (another result in the run's file): another sweep, whose chunks are not mixed in
    digest = defn.digest
    with open(os.path.join(sky, "tuned_parameters.json")) as f:
        saved = json.load(f)
    saved["raw"]["c_sky"] = [saved["raw"]["c_sky"] + 0.1] if isinstance(saved["raw"]["c_sky"], list) else \
        saved["raw"]["c_sky"] + 0.1
    with open(os.path.join(sky, "tuned_parameters.json"), "w") as f:
        json.dump(saved, f)
    assert sweep.load_definition(str(path)).digest != digest
    with raises_naming(ValueError, str(tmp_path / "o"), "digest", "--out"):
        sweep.run_sweep(str(path), str(tmp_path / "o"), progress=False)
    # a [vehicle] table that sets a field the run tuned is refused, naming the run's line
    path.write_text(SWEEP_HEAD + f"[vehicle]\nc1 = 1500.0\n[[controller]]\nkind = 'tuned'\nrun = {damper!r}\n")
    with raises_naming(ConfigError, "s.toml:15", "controller[0].run", "vehicle.c1", "[vehicle]"):
        sweep.load_definition(str(path))


def test_a_tuned_configuration_needs_a_finished_run(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SWEEP_HEAD + "[[controller]]\nkind = 'tuned'\nrun = 'runs/nothing-here'\n")
    with raises_naming(ConfigError, "s.toml:13", "controller[0].run", "'runs/nothing-here'", "tuned_parameters.json"):
        sweep.load_definition(str(path))
    path.write_text(SWEEP_HEAD + "[[controller]]\nkind = 'tuned'\n")
    with raises_naming(ConfigError, "s.toml:11", "controller[0]", "'run'"):
        sweep.load_definition(str(path))


@pytest.mark.slow
def test_each_grid_point_is_designed_once_and_its_design_gathered_to_its_realisations(tmp_path, monkeypatch):
    # an LQR design is a Riccati solve per car (44 ms in float64): the sweep designs each point once
    # (controllers.Designed) instead of each realisation, and gets what designing each car gives
    calls = []
    real = sweep.simulate_metrics
    monkeypatch.setattr(sweep, "simulate_metrics", lambda *a, **k: calls.append((a, k)) or real(*a, **k))
    path = tmp_path / "s.toml"
    path.write_text(SWEEP_HEAD + "[vehicle]\nactuator_tau = 0.01\n[[controller]]\nkind = 'lqr'\nheave = [1.0, 3.0]\n")
    sweep.run_sweep(str(path), str(tmp_path / "o"), progress=False)
    (car, ctrl, stream, dt), kw = calls[0]
    assert isinstance(ctrl, js.controllers.Designed) and ctrl.inner.gain.shape == (4, 4, 22)   # 2 points x 2
    assert float(ctrl.inner.gain[0, 0, 0]) != float(ctrl.inner.gain[2, 0, 0])                  # two designs
    per_car = ctrl.inner.replace(gain=None)                 # the same weights, designed by the engine car by car
    a, b = real(car, ctrl, stream, dt, **kw), real(car, per_car, stream, dt, **kw)
    for k in ("heave_acc_wk_rms", "tyre_load_ratio", "force_rms"):
        np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), rtol=1e-10, err_msg=k)   # two programs: rounding
    # a designed controller is its own prepare(); validate() and the name are the inner controller's
    one = js.controllers.designed(js.controllers.lqr(js.VehicleParams.paper()))
    assert one.prepare() is one and one.name == "lqr" and one.validate() is one


@pytest.mark.slow
def test_a_group_that_shares_one_car_and_controller_runs_them_unbatched(tmp_path, monkeypatch):
    # the article grid's case: one configuration per group over classes and speeds. Its car and its
    # controller go to the rollout without a batch axis (one set of design matrices: the rollout's
    # matrix products stay dots), whatever chunk holds them; a vehicle axis keeps them per element
    calls = []
    real = sweep.simulate_metrics
    monkeypatch.setattr(sweep, "simulate_metrics", lambda *a, **k: calls.append(a) or real(*a, **k))
    path = tmp_path / "s.toml"
    path.write_text(SWEEP_HEAD.replace("speeds = [20.0]", "speeds = [15.0, 25.0]") +
                    "[[controller]]\nkind = 'skyhook'\nc_sky = 4000.0\n")
    rows = sweep.run_sweep(str(path), str(tmp_path / "o"), chunk_size=2, progress=False)
    assert len(calls) == 2 and all(np.ndim(car.m) == 0 and np.ndim(ctrl.inner.c_sky) == 0 for car, ctrl, *_ in calls)
    again = tmp_path / "v.toml"   # the same grid with a vehicle axis: per element, the same numbers
    again.write_text(SWEEP_HEAD.replace("speeds = [20.0]", "speeds = [15.0, 25.0]") +
                     "[vehicle]\nm = [1600.0, 1700.0]\n[[controller]]\nkind = 'skyhook'\nc_sky = 4000.0\n")
    calls.clear()
    rows_v = sweep.run_sweep(str(again), str(tmp_path / "v"), chunk_size=8, progress=False)
    assert np.ndim(calls[0][0].m) == 1
    same = [r for r in rows_v if r["vehicle_m"] == 1600.0]
    for a, b in zip(rows, same):
        np.testing.assert_allclose(b["heave_acc_wk_rms_mean"], a["heave_acc_wk_rms_mean"], rtol=1e-10)
