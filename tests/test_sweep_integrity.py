"""A sweep's work plan and its output folder: chunks fixed by the recipe, every (point,
realisation) exactly once, one writer per folder, sizes refused up front, broken state named with
its fix. Most tests run a stand-in for the rollout (no compile); the concurrent-process tests run
real `jaxsusp sweep` processes with different device counts."""

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from jaxsusp import cli, io, limits, sweep, sweep_plots
from jaxsusp.config import ConfigError
from errors import raises_naming

RECIPE = """
[sweep]
name = "integrity"
seed = 5
realisations = {n}
duration = {duration}
dt = {dt}
warmup = 0.2
precision = "float64"
{extra}
[road]
classes = ["C"]
speeds = {speeds}

[[controller]]
kind = "passive"

[[controller]]
kind = "skyhook"
ideal = true
c_sky = 4000.0
"""


def recipe(tmp_path, name="s.toml", n=4, duration=0.5, dt=1e-3, speeds="[20.0, 30.0]", extra=""):
    path = tmp_path / name
    path.write_text(RECIPE.format(n=n, duration=duration, dt=dt, speeds=speeds, extra=extra))
    return str(path)


def fake_chunk(calls=None):
    """A stand-in for sweep._run_chunk (no compile) whose metrics tell every element apart."""
    def run(defn, elements, pad_to, history, group):
        if calls is not None:
            calls.append([(p.index, r) for p, r in elements])
        point = np.array([p.index for p, _ in elements])
        real = np.array([r for _, r in elements])
        return dict(heave_acc_rms=1000.0 * point + real, diverged=np.zeros(point.size, int),
                    diverged_step=-np.ones(point.size, int), point=point, realisation=real)
    return run


@pytest.fixture
def fake(monkeypatch):
    calls = []
    monkeypatch.setattr(sweep, "_run_chunk", fake_chunk(calls))
    return calls


def chunk_names(out):
    return sorted(f for f in os.listdir(os.path.join(out, "chunks")) if f.endswith(".npz"))


def read(out, name="results.csv"):
    with open(os.path.join(out, name), "rb") as f:
        return f.read()


# ------------------------------------------------------------------ the plan

def test_the_plan_is_the_recipes_whatever_the_devices_and_shards(tmp_path, fake, monkeypatch):
    # 2 groups x 2 speeds x 4 realisations = 8 elements each, chunk_size 3 in the recipe: 3 + 3 + 2
    path = recipe(tmp_path, extra="chunk_size = 3")
    names = {}
    for n_dev in (1, 2, 3):
        monkeypatch.setattr(sweep.jax, "local_device_count", lambda n=n_dev: n)
        out = str(tmp_path / f"d{n_dev}")
        assert sweep.run_sweep(path, out, shard=(0, 2), progress=False) is None
        assert sweep.run_sweep(path, out, shard=(1, 2), progress=False) is not None
        names[n_dev] = chunk_names(out)
        assert read(out) == read(str(tmp_path / "d1"))
    assert names[1] == names[2] == names[3] and len(names[1]) == 6
    # each chunk holds its range and the sweep's digest, the same arrays whatever the devices
    for f in names[1]:
        a, b = (io.load_npz(os.path.join(tmp_path, d, "chunks", f)) for d in ("d1", "d3"))
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
        assert a["range"].tolist()[2] - a["range"].tolist()[1] in (2, 3)


def test_a_huge_plan_holds_no_list(tmp_path):
    defn = sweep.load_definition(recipe(tmp_path, n=2 ** 31))
    start = time.perf_counter()
    plan = sweep._Plan(defn, 1024)
    assert len(plan) == 2 * -(-2 * 2 ** 31 // 1024)
    assert time.perf_counter() - start < 1.0


# ------------------------------------------------------------------ exactly once

def test_a_copied_chunk_is_refused_and_repaired(tmp_path, fake):
    path = recipe(tmp_path, extra="chunk_size = 3")
    out = str(tmp_path / "o")
    sweep.run_sweep(path, out, progress=False)
    good = read(out)
    names = chunk_names(out)
    shutil.copy(os.path.join(out, "chunks", names[0]), os.path.join(out, "chunks", names[1]))
    with pytest.raises(io.BrokenFileError, match=names[1]):
        sweep.run_sweep(path, out, progress=False)
    with pytest.raises(io.BrokenFileError, match=names[1]):
        sweep.summarise(sweep.load_definition(path), out)
    fake.clear()
    sweep.run_sweep(path, out, repair=True, progress=False)
    assert len(fake) == 1 and read(out) == good
    assert os.listdir(os.path.join(out, "chunks", "broken")) == [names[1]]


def test_assembly_refuses_missing_and_duplicated_elements(tmp_path, fake):
    path = recipe(tmp_path, extra="chunk_size = 3")
    out = str(tmp_path / "o")
    sweep.run_sweep(path, out, progress=False)
    defn = sweep.load_definition(path)
    names = chunk_names(out)
    os.remove(os.path.join(out, "results.csv"))
    with pytest.raises(ValueError, match="chunks"):
        sweep.summarise(defn, out, names[1:])
    # a chunk of another chunk size overlapping one of the plan's: its elements would count twice
    other = str(tmp_path / "other")
    sweep.run_sweep(path, other, chunk_size=2, progress=False)
    extra = chunk_names(other)[0]
    shutil.copy(os.path.join(other, "chunks", extra), os.path.join(out, "chunks", extra))
    with pytest.raises(ValueError, match=extra):
        sweep.summarise(defn, out, names + [extra])
    assert not os.path.exists(os.path.join(out, "results.csv"))
    with pytest.raises(ValueError, match="chunks"):     # and a run refuses the foreign file before any work
        sweep.run_sweep(path, out, progress=False)
    sweep.run_sweep(path, out, repair=True, progress=False)
    assert extra in os.listdir(os.path.join(out, "chunks", "broken"))
    assert read(out) == read(other)


def test_a_deleted_manifest_is_rebuilt_only_from_chunks_of_the_plan(tmp_path, fake):
    path = recipe(tmp_path)
    out = str(tmp_path / "o")
    sweep.run_sweep(path, out, chunk_size=3, progress=False)
    good = read(out)
    os.remove(os.path.join(out, "manifest.json"))
    os.remove(os.path.join(out, "chunks", chunk_names(out)[-1]))
    # another chunk size: its chunks are not this plan's, refused before any work
    fake.clear()
    with pytest.raises(ValueError, match="chunks"):
        sweep.run_sweep(path, out, chunk_size=4, progress=False)
    with pytest.raises(ValueError, match="chunks"):       # nor the recipe's default
        sweep.run_sweep(path, out, progress=False)
    assert fake == [] and not os.path.exists(os.path.join(out, "manifest.json"))
    # the chunk size the chunks have: the manifest is rebuilt, the missing chunk computed
    assert sweep.run_sweep(path, out, chunk_size=3, progress=False) is not None
    assert len(fake) == 1 and read(out) == good
    with open(os.path.join(out, "manifest.json")) as f:
        assert json.load(f)["chunk_size"] == 3
    # a resume without the override keeps the directory's chunk size; another one is refused
    assert sweep.run_sweep(path, out, progress=False) is not None and len(fake) == 1
    with raises_naming(ValueError, out, "--chunk-size 3"):
        sweep.run_sweep(path, out, chunk_size=5, progress=False)


def test_a_manifest_of_another_sweep_with_chunks_is_refused(tmp_path, fake):
    out = str(tmp_path / "o")
    sweep.run_sweep(recipe(tmp_path, n=4), out, progress=False)
    os.remove(os.path.join(out, "manifest.json"))
    # the same chunk names, another definition (a comment changes the digest): not rebuilt from them
    changed = recipe(tmp_path, name="t.toml", n=4, extra="# another sweep")
    with pytest.raises(io.BrokenFileError, match="g000"):
        sweep.run_sweep(changed, out, progress=False)


# ------------------------------------------------------------------ broken state

@pytest.mark.parametrize("damage", ["truncated", "empty", "bit-flipped"])
def test_a_broken_chunk_is_named_and_repaired(tmp_path, fake, damage):
    path = recipe(tmp_path, extra="chunk_size = 3")
    out = str(tmp_path / "o")
    sweep.run_sweep(path, out, progress=False)
    good = read(out)
    name = chunk_names(out)[2]
    file = os.path.join(out, "chunks", name)
    data = open(file, "rb").read()
    data = {"truncated": data[: len(data) // 2], "empty": b"",
            "bit-flipped": data[:200] + bytes([data[200] ^ 0x10]) + data[201:]}[damage]
    with open(file, "wb") as f:
        f.write(data)
    with pytest.raises(io.BrokenFileError, match=name):
        sweep.run_sweep(path, out, progress=False)
    fake.clear()
    sweep.run_sweep(path, out, repair=True, progress=False)
    assert len(fake) == 1 and read(out) == good and os.listdir(os.path.join(out, "chunks", "broken")) == [name]


@pytest.mark.parametrize("content", [b"[]", b"{not json", b"\xff\xfe\x00", b'{"digest": 3}'])
def test_a_broken_manifest_is_named_and_repaired(tmp_path, fake, content):
    path = recipe(tmp_path)
    out = str(tmp_path / "o")
    sweep.run_sweep(path, out, progress=False)
    good = read(out)
    with open(os.path.join(out, "manifest.json"), "wb") as f:
        f.write(content)
    with pytest.raises(io.BrokenFileError, match="manifest.json"):
        sweep.run_sweep(path, out, progress=False)
    fake.clear()
    sweep.run_sweep(path, out, repair=True, progress=False)
    assert fake == [] and read(out) == good
    assert json.loads(read(out, "manifest.json"))["digest"] == sweep.load_definition(path).digest


@pytest.mark.parametrize("content", [b"", b"[]", b"{\"start_configuration\": {\"parameters\": [\"c_sky\"]}, "
                                              b"\"raw\": {}}", b"\xff\xfe", b"{\"start_configuration\": 3}"])
def test_a_bad_tuned_parameters_file_is_named(tmp_path, content):
    run = tmp_path / "runs" / "sky"
    run.mkdir(parents=True)
    (run / "tuned_parameters.json").write_bytes(content)
    path = tmp_path / "s.toml"
    path.write_text(RECIPE.format(n=2, duration=0.5, dt=1e-3, speeds="[20.0]", extra="")
                    + f"\n[[controller]]\nkind = 'tuned'\nrun = {str(run)!r}\n")
    with pytest.raises(ConfigError, match="tuned_parameters.json") as e:
        sweep.load_definition(str(path))
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("name, damage", [
    ("results.csv", lambda text: text + b"1,2\n"),                                   # a ragged row
    ("summary.csv", lambda text: text.replace(b"passive", b"pass\xffive", 1)),       # not UTF-8
    ("manifest.json", lambda text: b"[]"),
    ("manifest.json", lambda text: b"{garbled"),
])
def test_plot_names_a_broken_csv_or_manifest(tmp_path, fake, name, damage):
    out = str(tmp_path / "o")
    sweep.run_sweep(recipe(tmp_path), out, progress=False)
    file = os.path.join(out, name)
    with open(file, "rb") as f:
        text = f.read()
    with open(file, "wb") as f:
        f.write(damage(text))
    load = {"results.csv": sweep_plots.load_results, "summary.csv": sweep_plots.plot_sweep,
            "manifest.json": sweep_plots.plot_sweep}[name]
    with pytest.raises(io.BrokenFileError, match=name) as e:
        load(out)
    assert "\n" not in str(e.value) and not os.path.exists(os.path.join(out, "plots"))


# ------------------------------------------------------------------ sizes

@pytest.mark.parametrize("change, name", [
    (dict(n=1_000_000_000), "realisations"),
    (dict(duration=1e9), "duration"),
])
def test_a_sweep_beyond_the_work_limit_is_refused_at_once(tmp_path, change, name):
    path = recipe(tmp_path, **change)
    start = time.perf_counter()
    with pytest.raises(limits.LimitError, match=name):
        sweep.run_sweep(path, str(tmp_path / "o"), progress=False)
    assert time.perf_counter() - start < 5.0 and not (tmp_path / "o").exists()


@pytest.mark.parametrize("change, key", [
    (dict(speeds="[20.0, 1e-300]"), "road.speeds"),
    (dict(speeds="[1e300]"), "road.speeds"),
    (dict(dt=1e-9, duration=1e-6), "sweep.dt"),
    (dict(n=2 ** 40), "sweep.realisations"),
])
def test_out_of_range_sizes_are_refused_with_the_key(tmp_path, change, key):
    with pytest.raises(ConfigError, match=key):
        sweep.load_definition(recipe(tmp_path, **change))


def test_a_grid_too_large_is_refused_before_it_is_expanded(tmp_path):
    speeds = "[" + ", ".join(str(10.0 + i / 100) for i in range(400)) + "]"
    path = tmp_path / "s.toml"
    path.write_text(RECIPE.format(n=1, duration=0.5, dt=1e-3, speeds=speeds, extra="")
                    + "\n[vehicle]\nm = [" + ", ".join(str(1500.0 + i) for i in range(400)) + "]\n")
    start = time.perf_counter()
    with pytest.raises(ConfigError, match="controller"):
        sweep.load_definition(str(path))
    assert time.perf_counter() - start < 5.0


def test_a_chunk_beyond_the_memory_budget_is_refused(tmp_path, fake):
    with pytest.raises(limits.LimitError, match="chunk_size"):
        sweep.run_sweep(recipe(tmp_path), str(tmp_path / "o"), max_memory=1e5, progress=False)
    assert fake == [] and not (tmp_path / "o").exists()


# ------------------------------------------------------------------ one writer per folder

def test_a_second_plain_run_into_a_folder_in_use_is_refused(tmp_path, fake):
    path = recipe(tmp_path)
    out = str(tmp_path / "o")
    with io.output_lock(out, "jaxsusp sweep"):
        with pytest.raises(io.OutputLocked, match=str(os.getpid())):
            sweep.run_sweep(path, out, progress=False)
        with pytest.raises(io.OutputLocked, match=str(os.getpid())):
            sweep.run_sweep(path, out, shard=(0, 2), progress=False)
    with io.output_lock(out, "jaxsusp sweep --shard 0/2", shared=True):   # shards run side by side, a plain run not
        assert sweep.run_sweep(path, out, shard=(1, 2), progress=False) is None
        with pytest.raises(io.OutputLocked, match=str(os.getpid())):
            sweep.run_sweep(path, out, progress=False)
    assert sweep.run_sweep(path, out, progress=False) is not None


def test_the_command_line_says_one_line_and_exits_2(tmp_path, fake, capsys):
    path = recipe(tmp_path)
    out = str(tmp_path / "o")
    with io.output_lock(out, "jaxsusp sweep"):
        assert cli.main(["sweep", path, "--out", out, "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(os.getpid()) in err[0]
    assert cli.main(["sweep", path, "--out", out, "--quiet"]) == 0
    with open(os.path.join(out, "manifest.json"), "w") as f:
        f.write("[]")
    capsys.readouterr()
    assert cli.main(["sweep", path, "--out", out, "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "manifest.json" in err[0]


# ------------------------------------------------------------------ processes together

def _start(path, out, shard, devices):
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}")
    return subprocess.Popen([sys.executable, "-m", "jaxsusp", "sweep", path, "--out", out, "--shard", shard,
                             "--quiet"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_shards_with_different_device_counts_started_together_equal_one_process(tmp_path):
    # the native kernel's controllers, 2 x 2 points x 3 realisations of 0.4 s in chunks of 2 elements;
    # three shards on 3, 1 and 2 devices, and a fourth of another shard count (1/2) on 3 devices that
    # races them on their chunks
    processes = [("0/3", 3), ("1/3", 1), ("2/3", 2), ("1/2", 3)]
    path = recipe(tmp_path, n=3, duration=0.4, extra="chunk_size = 2")
    one = str(tmp_path / "one")
    sweep.run_sweep(path, one, progress=False)
    out = str(tmp_path / "shards")
    procs = [_start(path, out, shard, devices) for shard, devices in processes]
    for p in procs:
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 0, stderr
    for name in ("results.csv", "summary.csv", "diverged.csv"):
        assert read(out, name) == read(one, name), name
    assert chunk_names(out) == chunk_names(one)
    for f in chunk_names(one):
        a, b = (io.load_npz(os.path.join(d, "chunks", f)) for d in (one, out))
        assert all(np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f") for k in a), f


@pytest.mark.slow
def test_xla_engine_chunks_do_not_depend_on_the_device_count(tmp_path):
    # lagging actuators run on the XLA engine, whose rounding depends on each device's batch: every
    # device runs one whole chunk per call, so 1, 2 and 3 devices give the same bits
    # (one controller, the lagged Skyhook, at four speeds: the 12 elements in 6 chunks of the two-controller
    # grid, one compiled program per process instead of two)
    path = tmp_path / "lag.toml"
    text = RECIPE.format(n=3, duration=0.4, dt=1e-3, speeds="[20.0, 30.0, 15.0, 25.0]", extra="chunk_size = 2")
    path.write_text(text.replace('[[controller]]\nkind = "passive"\n\n', "").replace("ideal = true\n", "")
                    + "\n[vehicle]\nactuator_tau = 0.01\n")
    one = str(tmp_path / "one")
    sweep.run_sweep(str(path), one, progress=False)
    out = str(tmp_path / "shards")
    procs = [_start(str(path), out, shard, devices) for shard, devices in (("0/2", 2), ("1/2", 3))]
    for p in procs:
        stdout, stderr = p.communicate(timeout=600)
        assert p.returncode == 0, stderr
    assert read(out) == read(one) and read(out, "summary.csv") == read(one, "summary.csv")
