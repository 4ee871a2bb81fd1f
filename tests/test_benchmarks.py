"""The benchmarks' entry point, result files and report, and their own JAX code paths, at toy size.

No timing is checked here (speed lives in benchmarks/): what is checked is that ``python3 -m benchmarks``
runs, that a run writes a JSON result with its machine, versions, commit and every figure paired with its
peer, and that ``report`` turns the results into a RESULTS.md under 10 KB. ``rollout`` calls the library's
private compiled rollout directly, to run the article's exact damper law (a regulariser the public entry
points reject); a change of that private signature once broke the default benchmark run at its agreement
check, after all the timings.
"""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

import jaxsusp as js

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), os.pardir))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from benchmarks import report  # noqa: E402
from benchmarks.__main__ import SUBCOMMANDS  # noqa: E402


def _bench(*args, **kw):
    return subprocess.run([sys.executable, "-m", "benchmarks", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, **kw)


def test_entry_point_lists_every_subcommand_and_each_has_help():
    p = _bench("--help")
    assert p.returncode == 0, p.stderr
    for name in [*SUBCOMMANDS, "all"]:
        assert f"  {name} " in p.stdout, name
    p = _bench("gpu", "--help")                 # a subcommand's own options (parsed before jax is imported)
    assert p.returncode == 0 and "--results-dir" in p.stdout and "--quick" in p.stdout, p.stderr
    assert _bench("no-such-benchmark").returncode == 2


@pytest.mark.slow
def test_quick_run_writes_a_json_result_and_report_renders_it(tmp_path, monkeypatch):
    """``all --quick --results-dir DIR`` with one cheap benchmark, ``gpu --quick`` (the XLA engine, roads
    streamed in the rollout) at 8 cars, in its own process: a JSON result with the machine, versions,
    commit, command and each figure with its peer; then DIR/RESULTS.md from it."""
    import benchmarks.__main__ as entry
    res_dir = tmp_path / "results"
    monkeypatch.setattr(entry, "QUICK_ALL", [("gpu", ["--batches", "8", "--duration", "0.05", "--repeats", "1"])])
    assert entry.run_all(["--quick", "--results-dir", str(res_dir)]) == 0
    (path,) = res_dir.glob("gpu-*.json")
    res = json.loads(path.read_text())
    assert res["benchmark"] == "gpu" and res["kind"] == "quick" and res["source"] == "measured"
    for key in ("cpu", "logical_cpus", "memory_gib", "accelerators"):
        assert key in res["machine"], key
    for key in ("python", "jax", "jaxlib", "numpy", "numba", "jaxsusp"):
        assert key in res["versions"], key
    assert set(res["git"]) == {"commit", "dirty"}
    assert res["command"].startswith("python3 -m benchmarks gpu --batches 8") and res["date"].endswith("Z")
    assert "--quick" in res["command"] and str(res_dir) in res["command"]
    (psmc,) = [f for f in res["figures"] if f["name"].startswith("psmc")]
    (passive,) = [f for f in res["figures"] if f["name"].startswith("passive")]
    assert psmc["peer"].startswith("passive") and psmc["peer_value"] == passive["value"] > 0
    assert psmc["ratio"] == pytest.approx(psmc["value"] / passive["value"])
    assert all(c["ok"] for c in res["checks"])                    # no car diverged

    text = (res_dir / "RESULTS.md").read_text()                 # written by `all`, beside its results
    assert len(text.encode()) <= report.MAX_BYTES
    assert "| psmc float32 B=8 |" in text and path.name in text and res["git"]["commit"][:10] in text
    assert "No recorded run - run `python3 -m benchmarks rollout`." in text


def _result(name, date, kind="default", n_figures=3, **kw):
    return dict(benchmark=name, kind=kind, date=date, command=f"python3 -m benchmarks {name}",
                machine={"cpu": "test cpu", "logical_cpus": 2, "memory_gib": 1.0, "accelerators": []},
                versions={"jax": "0"}, git={"commit": "0" * 40, "dirty": False}, checks=[],
                figures=[dict(name=f"{name} figure {i} " + "x" * 60, value=float(i + 1), unit="vehicle-s/s",
                              peer="a peer " + "y" * 40, peer_value=2.0, ratio=(i + 1) / 2.0, summary=True)
                         for i in range(n_figures)], **kw)


def test_report_picks_the_latest_full_run_and_stays_under_10_kb(tmp_path):
    """A later --quick run does not hide a full one; many figures are cut to fit, never the file's limit."""
    d = tmp_path / "results"
    d.mkdir()
    runs = {"rollout-a.json": _result("rollout", "2000-01-01T00:00:00Z", n_figures=1),
            "rollout-b.json": _result("rollout", "2000-01-02T00:00:00Z", n_figures=2),
            "rollout-c.json": _result("rollout", "2000-01-03T00:00:00Z", kind="quick", n_figures=3),
            "peers-a.json": _result("peers", "2000-01-01T00:00:00Z", kind="quick"),
            "fused-a.json": _result("fused", "2000-01-01T00:00:00Z", source="converted from RESULTS.md"),
            "broken.json": None}
    for benchmark in ("pipeline", "gradient", "psmc-parts", "gpu"):
        runs[f"{benchmark}-a.json"] = _result(benchmark, "2000-01-01T00:00:00Z", n_figures=200)
    for name, r in runs.items():
        (d / name).write_text("{not json" if r is None else json.dumps(r))
    text = report.write(str(d), str(tmp_path / "RESULTS.md"))
    assert len(text.encode()) <= report.MAX_BYTES
    assert "rollout-b.json" in text and "rollout-c.json" not in text          # the full run, not the quick one
    assert "quick run of 2000-01-01" in text                                   # peers: only a quick run
    assert "converted from RESULTS.md" in text
    assert "more summary rows" in text                                         # cut to fit, said so


def test_rollout_exact_damper_path_runs_and_matches_the_library():
    from benchmarks import rollout
    b = rollout.Bench(rollout.parse_args(["--batch", "4", "--duration", "0.5", "--results-dir", ""]))
    q = b.roads()
    exact = b.jax_exact("float64", 4)                # damper_eps = 1e-30: sqrt(|v|) sgn(v)
    lib = js.simulate_metrics(js.VehicleParams.paper(), js.controllers.passive(), q, b.dt,
                              weighted=False, bands=())["heave_acc_rms"]
    assert exact.shape == (4,) and np.all(np.isfinite(exact)) and np.all(exact > 0)
    # the library's regulariser (damper_eps = 3e-5) moves this metric by ~1e-5 relative
    rel = np.abs(exact - np.asarray(lib)) / np.asarray(lib)
    assert np.all(rel < 1e-3), rel
    assert np.any(rel > 0), "the exact path should differ from the regularised one by rounding at least"


def test_rollout_records_the_kind_of_its_run():
    """A run with any option off its default is a custom run, and recorded as one (the report prefers
    the latest run that is not a quick one)."""
    from benchmarks import rollout
    for default in ([], ["--batch", *map(str, rollout.DEFAULT_BATCH)], ["--duration", "10", "--repeats", "3"]):
        assert rollout.parse_args(default).kind == "default", default
    assert rollout.parse_args(["--quick"]).kind == "quick"
    for custom in (["--batch", "8"], ["--duration", "1"], ["--dt", "5e-4"], ["--devices", str(os.cpu_count() + 1)],
                   ["--repeats", "1"], ["--numpy-batch", "8"], ["--numpy-duration", "1"], ["--no-single-device"],
                   ["--single-device-variants", "kernel", "full"], ["--no-analysis"]):
        assert rollout.parse_args(custom).kind == "custom", custom


def test_fused_peer_kernel_agrees_with_the_numba_peer(tmp_path):
    """The fused benchmark's C kernel (the ceiling it measures) integrates the same car as peers.py."""
    if shutil.which("gcc") is None:
        pytest.skip("no gcc")
    pytest.importorskip("numba")
    from benchmarks import fused as bf
    lib = bf.build(str(tmp_path))
    rng = np.random.default_rng(1)
    q = np.cumsum(rng.standard_normal((64, 301, 4)), axis=1) * 2e-4
    p = bf.params_tuple(bf.PAPER)
    s_n, x_n = bf.rk4_rollout_numba(p, q, 1e-3)
    s_c, x_c = bf.fused(lib, np.ascontiguousarray(np.transpose(q, (1, 2, 0))), bf._constants(p, q.dtype), 1e-3)
    np.testing.assert_allclose(s_c, s_n, rtol=1e-12)
    np.testing.assert_allclose(x_c, x_n, rtol=1e-9, atol=1e-15)
    assert bf.parse_args([]).kind == "default" and bf.parse_args(["--batch", "64"]).kind == "custom"
