"""Results as tables (jaxsusp.tables): trajectories and metrics to pandas and xarray, one-line reprs and
HTML tables, a sweep's and a tuning run's output directories loaded as DataFrames with their units."""

import csv
import json
import os
import warnings

import jax
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import io, sweep, tables
from jaxsusp.engine.result import Metrics
from errors import raises_naming
from tuning_helpers import RECIPE, rising, write_recipe  # noqa: F401  (rising: a fixture)

pd = pytest.importorskip("pandas")

N = 6


def trajectory(batch=()):
    """A trajectory of made-up numbers (no rollout): every field a distinct array of its shape."""
    r = np.random.default_rng(len(batch))
    arr = lambda *tail: r.normal(size=batch + (N,) + tail)  # noqa: E731
    diverged = np.zeros(batch, bool)
    if batch:
        diverged.reshape(-1)[-1] = True
    return js.Trajectory(t=np.arange(N) * 1e-3, x=arr(14), u=arr(4), command=arr(4), q=arr(4), body_accel=arr(3),
                         suspension_deflection=arr(4), suspension_velocity=arr(4), tyre_deflection=arr(4),
                         diverged=diverged, diverged_step=np.where(diverged, 3, -1).astype(np.int32),
                         controller_state=(), dt=1e-3)


def metrics(n=3, engine="native"):
    r = np.random.default_rng(n)
    values = {"heave_acc_rms": r.uniform(0.3, 0.6, n), "tyre_load_ratio": r.uniform(0.1, 0.3, n),
              "pitch_acc_band_0p5_4_rms": r.uniform(0.1, 0.2, n), "diverged": np.zeros(n)}
    return Metrics(values, engine=engine)


# ------------------------------------------------------------------------------ trajectories


def test_one_cars_frame_has_the_time_as_index_and_named_columns_equal_to_the_arrays():
    tr = trajectory()
    df = tr.to_dataframe()
    assert df.index.name == "time" and np.array_equal(df.index.to_numpy(), tr.t)
    assert list(df.columns[:7]) == ["z", "theta", "phi", "zu_fl", "zu_fr", "zu_rl", "zu_rr"] and "car" not in df
    assert len(df.columns) == 14 + 4 * 6 + 3
    for name, field, i in (("z", "x", 0), ("phi", "x", 2), ("zu_rr", "x", 6), ("dz", "x", 7), ("dzu_rr", "x", 13),
                           ("u_fl", "u", 0), ("command_rr", "command", 3), ("q_rl", "q", 2),
                           ("heave_acc", "body_accel", 0), ("roll_acc", "body_accel", 2),
                           ("susp_defl_fr", "suspension_deflection", 1), ("susp_vel_fl", "suspension_velocity", 0),
                           ("tyre_defl_rr", "tyre_deflection", 3)):
        np.testing.assert_array_equal(df[name].to_numpy(), getattr(tr, field)[:, i], err_msg=name)
    units = df.attrs["units"]
    assert units["time"] == "s" and units["z"] == "m" and units["theta"] == "rad" and units["dphi"] == "rad/s"
    assert units["heave_acc"] == "m/s^2" and units["pitch_acc"] == "rad/s^2" and units["u_fl"] == "N"
    assert set(units) == {"time", *df.columns}


def test_a_batch_is_in_long_form_with_a_car_column():
    tr = trajectory((2, 3))
    df = tr.to_dataframe()
    assert df.columns[0] == "car" and len(df) == 6 * N and sorted(set(df["car"])) == list(range(6))
    x = tr.x.reshape(6, N, 14)
    for car in (0, 4):
        one = df[df["car"] == car]
        np.testing.assert_array_equal(one.index.to_numpy(), tr.t)
        np.testing.assert_array_equal(one["theta"].to_numpy(), x[car, :, 1])
        np.testing.assert_array_equal(one["tyre_defl_fl"].to_numpy(), tr.tyre_deflection.reshape(6, N, 4)[car, :, 0])
    # the long form pivots back to one column per car
    wide = df.pivot_table(index="time", columns="car", values="z")
    np.testing.assert_array_equal(wide.to_numpy(), x[:, :, 0].T)


def test_to_xarray_has_car_and_time_dimensions_with_units():
    pytest.importorskip("xarray")
    tr = trajectory((2,))
    ds = tr.to_xarray()
    assert ds["z"].dims == ("car", "time") and ds.sizes == {"car": 2, "time": N}
    np.testing.assert_array_equal(ds["z"].values, tr.x[..., 0])
    np.testing.assert_array_equal(ds["u_rr"].values, tr.u[..., 3])
    np.testing.assert_array_equal(ds["time"].values, tr.t)
    assert ds["heave_acc"].attrs["units"] == "m/s^2" and ds["time"].attrs["units"] == "s"
    assert ds["diverged"].dims == ("car",) and ds["diverged"].values.tolist() == [False, True]
    one = trajectory().to_xarray()
    assert one["z"].dims == ("time",) and "car" not in one.dims


# ----------------------------------------------------------------------------------- metrics


def test_metrics_to_dataframe_is_one_row_per_car_with_units():
    m = metrics(3)
    df = m.to_dataframe()
    assert df.index.name == "car" and list(df.index) == [0, 1, 2] and list(df.columns) == list(m)
    np.testing.assert_array_equal(df["heave_acc_rms"].to_numpy(), m["heave_acc_rms"])
    assert df.attrs["units"]["heave_acc_rms"] == "m/s^2" and df.attrs["units"]["tyre_load_ratio"] == "-"
    assert df.attrs["units"]["pitch_acc_band_0p5_4_rms"] == "rad/s^2" and df.attrs["engine"] == "native"
    one = Metrics({k: v[0] for k, v in m.items()}, engine="xla").to_dataframe()
    assert len(one) == 1 and one["tyre_load_ratio"].iloc[0] == m["tyre_load_ratio"][0]
    with raises_naming(ValueError, "heave_acc_rms", "tyre_load_ratio"):
        Metrics({"heave_acc_rms": np.zeros(2), "tyre_load_ratio": np.zeros(3)}).to_dataframe()


def test_reprs_are_one_short_line_without_array_dumps():
    big = metrics(5000)
    texts = [repr(trajectory()), repr(trajectory((400, 2))), repr(big), repr(metrics(1)),
             repr(jax.eval_shape(lambda m: m, big))]          # abstract values: shapes, no numbers
    for text in texts:
        assert "\n" not in text and len(text) < 200, text
        assert "Array(" not in text and "[" not in text and "..." not in text, text
    assert "(400, 2)" in texts[1] and "1 of 800 diverged" in texts[1]
    mean = float(np.mean(big["heave_acc_rms"]))
    assert "native" in texts[2] and "(5000,)" in texts[2] and f"{mean:.4g}" in texts[2]
    assert "(5000,)" in texts[4]


def test_html_reprs_are_tables():
    m = metrics(8)
    text = m._repr_html_()
    assert text.startswith("<table") and text.endswith("</table>")
    v = m["heave_acc_rms"]
    half = 1.96 * np.std(v, ddof=1) / np.sqrt(v.size)
    for number in (np.mean(v), np.mean(v) - half, np.mean(v) + half):
        assert f"<td>{number:.4g}</td>" in text
    assert "tyre_load_ratio" in text and "m/s^2" in text
    tr = trajectory((2,))._repr_html_()
    assert tr.startswith("<table") and "suspension_deflection" in tr and "(2, 6, 4)" in tr and "m/s^2" in tr


def test_an_unknown_metric_names_the_closest():
    with raises_naming(KeyError, "heave_acc_rms"):
        metrics()["heave_acc_rsm"]


# ---------------------------------------------------------------------------------- CSV files


def test_csv_booleans_are_true_false_and_an_empty_table_is_its_header(tmp_path):
    io.write_csv_atomic(tmp_path / "a.csv", [dict(a=True, b=1), dict(a=False, b=2)])
    assert (tmp_path / "a.csv").read_text() == "a,b\ntrue,1\nfalse,2\n"
    assert pd.read_csv(tmp_path / "a.csv")["a"].dtype == bool
    io.write_csv_atomic(tmp_path / "e.csv", [], columns=["x", "y"])
    assert (tmp_path / "e.csv").read_text() == "x,y\n"
    with raises_naming(ValueError, "'b'"):
        io.write_csv_atomic(tmp_path / "f.csv", [dict(a=1, b=2)], columns=["a"])


# ---------------------------------------------------------------------------------------- sweeps

SWEEP = """
[sweep]
name = "tables"
seed = 7
realisations = 3
duration = 1.0
warmup = 0.5

[road]
classes = ["C", "D"]
speeds = [15.0, 30.0]

[[controller]]
kind = "passive"

[[controller]]
kind = "skyhook"
ideal = true
c_sky = [2000.0, 4000.0]
"""


@pytest.fixture
def fake_chunks(monkeypatch):
    """Chunks without a rollout: metrics that tell the elements apart; ``bad`` lists the diverged
    (point, realisation) elements."""
    bad = []

    def run(defn, elements, pad_to, history, group):
        point = np.array([p.index for p, _ in elements])
        real = np.array([r for _, r in elements])
        div = np.array([(int(p), int(r)) in bad for p, r in zip(point, real)])
        return dict(heave_acc_rms=np.where(div, np.nan, 1.0 + point + 0.1 * real), tyre_load_ratio=0.1 * point,
                    diverged=div.astype(int), diverged_step=np.where(div, 5, -1), point=point, realisation=real,
                    engine=np.full(point.size, "native"))

    monkeypatch.setattr(sweep, "_run_chunk", run)
    return bad


def run_tiny(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SWEEP)
    out = str(tmp_path / "o")
    sweep.run_sweep(str(path), out, chunk_size=8, progress=False)
    return out


def test_a_sweep_loads_with_one_config_per_controller_configuration(tmp_path, fake_chunks):
    out = run_tiny(tmp_path)
    t = js.load_sweep(out)
    assert isinstance(t, tables.SweepTables) and len(t.results) == 3 * 2 * 2 * 3 and len(t.summary) == 12
    configs = {"passive", "skyhook-ideal c_sky=2000", "skyhook-ideal c_sky=4000"}
    assert set(t.results["config"]) == set(t.summary["config"]) == configs
    # a config names one configuration: one controller and one set of options each
    assert (t.summary.groupby("config")[["controller", "ctrl_c_sky"]].nunique(dropna=False) == 1).all().all()
    wide = t.summary.pivot_table(index=["road_class", "speed"], columns="config", values="heave_acc_rms_mean")
    assert set(wide.columns) == configs and wide.shape == (4, 3)
    per_real = t.results.pivot_table(index=["road_class", "speed", "realisation"], columns="config",
                                     values="heave_acc_rms")
    assert per_real.shape == (12, 3) and not per_real.isna().any().any()
    # booleans load as booleans: the flag, and an option some rows lack
    assert t.results["diverged"].dtype == bool and not t.results["diverged"].any()
    ideal = t.summary.set_index("config")["ctrl_ideal"]
    assert ideal.dtype == "boolean" and ideal.loc["skyhook-ideal c_sky=2000"].all() and ideal.loc["passive"].isna().all()
    with open(os.path.join(out, "results.csv"), newline="") as f:
        assert {r["diverged"] for r in csv.DictReader(f)} == {"false"}
    # nothing diverged: diverged.csv is a header, which pandas reads as no rows of typed columns
    lines = open(os.path.join(out, "diverged.csv")).read().splitlines()
    assert len(lines) == 1 and {"point", "config", "realisation", "seed", "key_data", "step"} <= set(lines[0].split(","))
    assert len(t.diverged) == 0 and t.diverged["point"].dtype == t.results["point"].dtype
    # every file begins with every point's columns, options a passive point lacks among them
    for frame in (t.results, t.summary, t.diverged):
        cols = list(frame.columns)
        assert cols[:3] == ["point", "controller", "config"] and cols.index("ctrl_c_sky") < cols.index("speed") + 4
    # every column's unit: in columns.json and in the frames' attrs
    sidecar = json.load(open(os.path.join(out, tables.COLUMNS_FILE)))
    for name, frame in (("results.csv", t.results), ("summary.csv", t.summary), ("diverged.csv", t.diverged)):
        assert list(sidecar[name]) == list(frame.columns) and frame.attrs["units"] == sidecar[name]
    assert t.results.attrs["units"]["heave_acc_rms"] == "m/s^2" and t.results.attrs["units"]["speed"] == "m/s"
    assert t.summary.attrs["units"]["heave_acc_rms_ci95_hi"] == "m/s^2"
    assert t.summary.attrs["units"]["ctrl_c_sky"] == "N s/m" and t.summary.attrs["units"]["gd_n0"] == "m^3"
    assert t.summary.attrs["units"]["tyre_load_ratio_mean"] == "-" and t.summary.attrs["units"]["config"] == ""


def test_diverged_rows_carry_their_config_and_load_without_columns_json(tmp_path, fake_chunks):
    fake_chunks.append((5, 1))
    out = run_tiny(tmp_path)
    os.remove(os.path.join(out, tables.COLUMNS_FILE))      # a directory without the sidecar: the same units
    t = tables.load_sweep(out)
    assert len(t.diverged) == 1 and t.diverged["point"].iloc[0] == 5 and t.diverged["step"].iloc[0] == 5
    assert t.diverged["config"].iloc[0] == t.summary.set_index("point").loc[5, "config"]
    assert int(t.results["diverged"].sum()) == 1 and t.summary.set_index("point").loc[5, "n_diverged"] == 1
    assert t.diverged["key_data"].map(len).tolist() == [16]
    assert t.results.attrs["units"]["heave_acc_rms"] == "m/s^2" and t.diverged.attrs["units"]["step"] == ""


def test_line_labels_tell_close_numbers_apart():
    rows = [dict(controller="s", ctrl_c_sky=2000.0001, layout="delayed"),
            dict(controller="s", ctrl_c_sky=2000.0002, layout="delayed"), dict(controller="p", layout="delayed")]
    assert tables.line_labels(rows) == ["s c_sky=2000.0001", "s c_sky=2000.0002", "p"]


def test_a_label_names_one_kind(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SWEEP.replace('kind = "skyhook"', 'kind = "skyhook"\nlabel = "passive"'))
    with raises_naming(ValueError, "controller[1].label", "'passive'"):
        sweep.load_definition(str(path))


def test_a_folder_without_results_is_named(tmp_path):
    with raises_naming(ValueError, str(tmp_path), "results.csv"):
        js.load_sweep(tmp_path)
    with raises_naming(ValueError, str(tmp_path), "tuned_parameters.json"):
        js.load_tune(tmp_path)


# ------------------------------------------------------------------------------------------ tuning

TUNED = dict(recipe="tiny", family="psmc", start={"T": 0.02, "k1": [4.0, 4.0, 4.0], "vehicle.c1": 1600.0},
             tuned={"T": 0.025, "k1": [5.0, 4.0, 2.0], "vehicle.c1": 1800.0},
             validation_before={"loss": 1.0, "heave_acc_rms": 0.5}, validation_after={"loss": 0.8, "heave_acc_rms": 0.4})


def test_load_tune_reads_the_parameters_and_the_checkpoints_history(tmp_path):
    io.write_json_atomic(tmp_path / "tuned_parameters.json", TUNED)
    io.save_npz_atomic(tmp_path / "checkpoint.npz", dict(history=np.array([[1, 2.0, np.nan], [2, 1.5, 1.2]])))
    t = js.load_tune(tmp_path)
    assert list(t.history.columns) == ["step", "train_loss", "val_loss"] and t.history["step"].tolist() == [1, 2]
    assert t.history["train_loss"].tolist() == [2.0, 1.5] and np.isnan(t.history["val_loss"].iloc[0])
    p = t.parameters
    assert list(p.index) == ["T", "k1[0]", "k1[1]", "k1[2]", "vehicle.c1"]
    assert p.loc["k1[2]", "before"] == 4.0 and p.loc["k1[2]", "after"] == 2.0 and p.loc["k1[2]", "ratio"] == 0.5
    assert p.loc["T", "unit"] == "s" and p.loc["vehicle.c1", "unit"] == "N s/m" and p.loc["k1[0]", "unit"] == "1/s"
    v = t.validation
    assert v.loc["loss", "after"] == 0.8 and v.loc["heave_acc_rms", "unit"] == "m/s^2"
    assert v.loc["heave_acc_rms", "ratio"] == pytest.approx(0.8)
    # a run that wrote history.csv: its columns, the tuned parameters along the run among them
    io.write_csv_atomic(tmp_path / "history.csv", dict(step=[1, 2], train_loss=[2.0, 1.5], val_loss=[None, 1.2],
                                                       T=[0.021, 0.025]))
    h = js.load_tune(tmp_path).history
    assert list(h.columns) == ["step", "train_loss", "val_loss", "T"] and h["T"].tolist() == [0.021, 0.025]
    assert h.attrs["units"]["T"] == "s" and h.attrs["units"]["val_loss"] == "-"


@pytest.mark.slow
def test_load_tune_reads_a_runs_output_directory(tmp_path, rising):
    out = tmp_path / "o"
    with warnings.catch_warnings():        # the stand-in's validation loss rises by design
        warnings.simplefilter("ignore", js.tune.RisingLossWarning)
        js.tune.run_recipe(write_recipe(tmp_path, RECIPE.replace("steps = 2", "steps = 3\neval_every = 2")),
                           str(out), progress=False)
    t = js.load_tune(out)
    assert t.history["step"].tolist() == [1, 2, 3] and t.history["val_loss"].notna().tolist() == [False, True, True]
    saved = json.load(open(out / "tuned_parameters.json"))
    assert list(t.parameters.index) == ["c_sky"] and t.parameters.loc["c_sky", "unit"] == "N s/m"
    assert t.parameters.loc["c_sky", "before"] == saved["start"]["c_sky"]
    assert t.parameters.loc["c_sky", "after"] == saved["tuned"]["c_sky"]
    assert t.validation.index[0] == "loss" and t.validation.loc["loss", "after"] == saved["validation_after"]["loss"]
