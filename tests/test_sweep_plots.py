"""Sweep figures: loaders, improvement ratios, PNG files, error messages (one tiny sweep)."""

import json
import math
import os

import numpy as np
import pytest
from matplotlib.figure import Figure

from jaxsusp import io, sweep, sweep_plots as sp, tables
from errors import raises_naming

TOML = """
[sweep]
name = "plots-test"
seed = 3
realisations = 3
duration = 1.0
warmup = 0.5
precision = "float64"

[road]
classes = ["B", "C"]
speeds = [15.0, 30.0]

[[controller]]
kind = "passive"

[[controller]]
kind = "skyhook"
ideal = true
c_sky = 3000.0
"""
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(output directory, the summary rows run_sweep returned)."""
    root = tmp_path_factory.mktemp("sweep")
    path = root / "tiny.toml"
    path.write_text(TOML)
    out = root / "out"
    # 1 s at 15 and 30 m/s in chunks of 4, as test_sweep's running tests: the same compiled programs
    # (in a whole-suite run, loaded from the session's compilation cache)
    rows = sweep.run_sweep(str(path), str(out), chunk_size=4, progress=False)
    assert rows is not None and len(rows) == 8
    return str(out), rows


@pytest.fixture
def out(run):
    return run[0]


def test_loaders_convert_numbers(out):
    summary = sp.load_summary(out)
    results = sp.load_results(out)
    assert len(summary) == 2 * 2 * 2 and len(results) == 8 * 3
    r = summary[0]
    assert isinstance(r["point"], int) and isinstance(r["n"], int) and r["n"] == 3
    assert isinstance(r["speed"], float) and isinstance(r["gd_n0"], float)
    assert isinstance(r["controller"], str) and isinstance(r["road_class"], str) and r["road_class"] == "B"
    assert isinstance(r["heave_acc_rms_mean"], float) and r["heave_acc_rms_ci95_lo"] < r["heave_acc_rms_mean"]
    assert r["controller"] == "passive" and r["ctrl_c_sky"] is None      # empty field
    sky = [x for x in summary if x["controller"] == "skyhook-ideal"]
    assert len(sky) == 4 and all(x["ctrl_c_sky"] == 3000.0 for x in sky)
    assert {x["realisation"] for x in results} == {0, 1, 2}
    assert all(x["diverged"] == 0 and isinstance(x["heave_acc_rms"], float) for x in results)
    # the summary's mean is the mean of the results
    vals = [x["heave_acc_rms"] for x in results if x["point"] == r["point"]]
    assert math.isclose(sum(vals) / 3, r["heave_acc_rms_mean"], rel_tol=1e-12)


def test_pandas_loads_the_tables_the_loaders_read(out):
    t = tables.load_sweep(out)
    summary, results = sp.load_summary(out), sp.load_results(out)
    # the config column is the configurations' line label
    assert t.summary["config"].tolist() == [r["config"] for r in summary] == sp.line_labels(summary)
    assert set(t.results["config"]) == {"passive", "skyhook-ideal"}
    np.testing.assert_array_equal(t.summary["heave_acc_rms_mean"], [r["heave_acc_rms_mean"] for r in summary])
    np.testing.assert_array_equal(t.results["tyre_load_ratio"], [r["tyre_load_ratio"] for r in results])
    assert t.results["diverged"].dtype == bool and [r["diverged"] for r in results] == [False] * len(results)
    assert len(t.diverged) == 0 and t.summary.attrs["units"]["pitch_acc_rms_mean"] == "rad/s^2"


def test_improvement_table(out, run):
    rows = sp.load_summary(out)
    own = sp.improvement_table(rows, "heave_acc_rms", "passive", include_baseline=True)
    assert own["passive"] == {(c, s): 1.0 for c in ("B", "C") for s in (15.0, 30.0)}
    table = sp.improvement_table(rows, "heave_acc_rms", "passive")
    assert list(table) == ["skyhook-ideal"]
    mean = {(r["controller"], r["road_class"], r["speed"]): r["heave_acc_rms_mean"] for r in rows}
    for (c, s), ratio in table["skyhook-ideal"].items():
        assert ratio == pytest.approx(mean[("skyhook-ideal", c, s)] / mean[("passive", c, s)], rel=1e-12)
        assert 0 < ratio < 1                                   # skyhook improves comfort
    # a copy of the baseline under another label compares as exactly 1
    copy = [dict(r, controller="passive-copy") for r in rows if r["controller"] == "passive"]
    assert set(sp.improvement_table(rows + copy, "tyre_load_ratio")["passive-copy"].values()) == {1.0}
    # run_sweep's returned rows work too (numbers, no empty ctrl_ fields)
    assert sp.improvement_table(run[1])["skyhook-ideal"] == table["skyhook-ideal"]


def test_line_labels_name_the_varying_parameters(out):
    rows = sp.load_summary(out)
    extra = [dict(r, ctrl_c_sky=6000.0, point=r["point"] + 100) for r in rows if r["controller"] == "skyhook-ideal"]
    labels = sp.line_labels(rows + extra, units=True)                   # with the parameters' units
    assert set(labels) == {"passive", "skyhook-ideal c_sky=3000 N s/m", "skyhook-ideal c_sky=6000 N s/m"}
    variants = [dict(r, vehicle_m=m) for r in rows for m in (1280.0, 1600.0)]
    assert "passive m=1600 kg" in sp.line_labels(variants, units=True)
    table = sp.improvement_table(variants, "heave_acc_rms")            # matched per vehicle variant, by config
    assert set(table) == {"skyhook-ideal m=1280", "skyhook-ideal m=1600"}
    assert table["skyhook-ideal m=1280"] == table["skyhook-ideal m=1600"]
    # a dimensionless option has no unit; a vector of mixed units is named in parentheses
    mixed = [dict(rows[0], controller="psmc", ctrl_rate=r, ctrl_eta=e, point=i)
             for i, (r, e) in enumerate(((0.6, "0.1;0.1;0.2"), (1.2, "0.2;0.2;0.4")))]
    assert sp.line_labels(mixed, units=True)[0] == "psmc rate=0.6 eta=0.1;0.1;0.2 (m/s^2, rad/s^2)"
    # the legend of the figure says them too
    fig = sp.metric_vs_speed(rows + extra, "heave_acc_rms")
    legend = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    assert "skyhook-ideal c_sky=6000 N s/m" in legend


def test_figures(out):
    rows = sp.load_summary(out)
    fig = sp.metric_vs_speed(rows, "pitch_acc_rms", title="t")
    assert isinstance(fig, Figure) and len(fig.axes) == 2                # one per road class
    assert len(fig.axes[0].get_lines()) == 2                             # one per controller
    assert "rad/s" in fig.axes[0].get_ylabel() and fig.axes[0].get_xlabel() == "speed [m/s]"
    assert fig.axes[0].get_title().startswith("ISO 8608 class B")
    heat = sp.improvement_heatmap(rows, "heave_acc_rms")
    texts = [t.get_text() for t in heat.axes[0].texts]
    assert len(texts) == 4 and all(t.startswith("0.") for t in texts)
    assert sp.metric_unit("roll_acc_band_10_20_rms") == "rad/s^2" and sp.metric_unit("x") is None


@pytest.mark.slow
def test_plot_sweep_writes_pngs(out):
    paths = sp.plot_sweep(out)
    names = sorted(os.path.basename(p) for p in paths)
    expect = sorted(f"{m}_{k}.png" for m in sp.DEFAULT_METRICS for k in ("vs_speed", "improvement"))
    assert names == expect
    for p in paths:
        assert os.path.dirname(p) == os.path.join(out, "plots")
        with open(p, "rb") as f:
            assert f.read(8) == PNG
    assert not [f for f in os.listdir(os.path.join(out, "plots")) if f.endswith(".tmp")]


def test_plot_writes_every_format_at_the_dpi_asked(out, tmp_path, capsys):
    from jaxsusp.cli import main

    assert main(["plot", out, "--metric", "heave_acc_rms", "--format", "png,svg", "--dpi", "40"]) == 0
    paths = capsys.readouterr().out.split()
    names = sorted(os.path.basename(p) for p in paths)
    assert names == sorted(f"heave_acc_rms_{k}.{e}" for k in ("vs_speed", "improvement") for e in ("png", "svg"))
    fig = sp.metric_vs_speed(sp.load_summary(out), "heave_acc_rms")
    with open(os.path.join(out, "plots", "heave_acc_rms_vs_speed.png"), "rb") as f:
        head = f.read(24)
    assert int.from_bytes(head[16:20], "big") == round(fig.get_figwidth() * 40)     # pixels = inches x dpi
    with open(os.path.join(out, "plots", "heave_acc_rms_vs_speed.svg"), "rb") as f:
        assert b"<svg" in f.read(400)
    assert main(["plot", out, "--format", "gif"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxsusp: error: argument --format") and "png, pdf, svg" in err
    with raises_naming(ValueError, "formats", "'gif'", "png"):
        sp.plot_sweep(out, formats=("png", "gif"))
    with raises_naming(ValueError, "dpi", "0"):
        sp.plot_sweep(out, dpi=0)


def test_the_sweep_records_its_precision(out, capsys):
    from jaxsusp.cli import main

    with open(os.path.join(out, "manifest.json")) as f:
        assert json.load(f)["precision"] == "float64"
    assert {r["precision"] for r in sp.load_summary(out)} == {"float64"}
    assert {r["precision"] for r in sp.load_results(out)} == {"float64"}
    # the finished sweep run again: assembled from its chunks, the table printed with the precision
    assert main(["sweep", os.path.join(os.path.dirname(out), "tiny.toml"), "--out", out, "--quiet"]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "precision: float64"


def test_no_baseline_skips_heatmap(out, tmp_path):
    rows = [r for r in sp.load_summary(out) if r["controller"] != "passive"]
    io.write_csv_atomic(tmp_path / "summary.csv", rows)
    paths = sp.plot_sweep(str(tmp_path), ["heave_acc_rms", "heave_acc_band_0_5_rms"])
    assert [os.path.basename(p) for p in paths] == ["heave_acc_rms_vs_speed.png", "heave_acc_band_0_5_rms_vs_speed.png"]
    with raises_naming(ValueError, "baseline", "'passive'"):
        sp.improvement_heatmap(rows)


def test_plot_sweep_skips_the_heatmap_of_a_metric_zero_for_the_baseline(out, tmp_path, capsys):
    from jaxsusp.cli import main

    paths = sp.plot_sweep(out, ["force_rms", "heave_acc_rms"])        # the passive car has no force
    assert sorted(os.path.basename(p) for p in paths) == ["force_rms_vs_speed.png", "heave_acc_rms_improvement.png",
                                                          "heave_acc_rms_vs_speed.png"]
    err = capsys.readouterr().err
    assert err == "note: no force_rms_improvement.png: passive's force_rms is 0 at every point (no ratio to it)\n"
    assert main(["plot", out, "--metric", "force_rms"]) == 0
    captured = capsys.readouterr()
    assert captured.err.startswith("jaxsusp: note: no force_rms_improvement.png") and captured.err.count("\n") == 1
    assert captured.out.strip().endswith("force_rms_vs_speed.png") and "improvement" not in captured.out


def test_errors(out, tmp_path):
    with raises_naming(ValueError, str(tmp_path), "summary.csv"):
        sp.plot_sweep(str(tmp_path))
    with raises_naming(ValueError, str(tmp_path), "results.csv"):
        sp.load_results(str(tmp_path))
    with raises_naming(ValueError, "metric", "'heave_rms'", "heave_acc_rms"):
        sp.plot_sweep(out, ["heave_acc_rms", "heave_rms"])
    rows = sp.load_summary(out)
    with raises_naming(ValueError, "metric", "'bogus'"):
        sp.metric_vs_speed(rows, "bogus")
    with raises_naming(ValueError, "baseline", "'lqr'", "passive", "skyhook-ideal"):
        sp.improvement_table(rows, "heave_acc_rms", "lqr")
    kept = [{k: v for k, v in r.items() if not k.startswith("force_rms")} for r in rows]
    with raises_naming(ValueError, "metric", "'force_rms'"):
        sp.metric_vs_speed(kept, "force_rms")


def test_plot_sweep_writes_nothing_when_a_figure_fails(out, tmp_path):
    # a second passive configuration at every cell: the vs-speed figures could be drawn, the
    # improvement heat map cannot; no figure may be written before the error
    rows = sp.load_summary(out)
    copy = [dict(r, point=r["point"] + 100) for r in rows if r["controller"] == "passive"]
    io.write_csv_atomic(tmp_path / "summary.csv", rows + copy)
    with raises_naming(ValueError, "baseline", "'passive'"):
        sp.plot_sweep(str(tmp_path))
    assert not (tmp_path / "plots").exists()
