"""The benchmarks' own JAX code paths, at toy size (no timing: speed lives in benchmarks/).

``bench_rollout`` calls the library's private compiled rollout directly, to run the article's
exact damper law (a regulariser the public entry points reject); a change of that private
signature once broke the default benchmark run at its agreement check, after all the timings.
"""

import importlib.util
import os

import numpy as np

import jaxsusp as js

_BENCH = os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "bench_rollout.py")


def _bench_rollout():
    spec = importlib.util.spec_from_file_location("bench_rollout", _BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_rollout_exact_damper_path_runs_and_matches_the_library():
    br = _bench_rollout()
    b = br.Bench(br.parse_args(["--batch", "4", "--duration", "0.5", "--out", ""]))
    q = b.roads()
    exact = b.jax_exact("float64", 4)                # damper_eps = 1e-30: sqrt(|v|) sgn(v)
    lib = js.simulate_metrics(js.VehicleParams.paper(), js.controllers.passive(), q, b.dt,
                              weighted=False, bands=())["heave_acc_rms"]
    assert exact.shape == (4,) and np.all(np.isfinite(exact)) and np.all(exact > 0)
    # the library's regulariser (damper_eps = 3e-5) moves this metric by ~1e-5 relative
    rel = np.abs(exact - np.asarray(lib)) / np.asarray(lib)
    assert np.all(rel < 1e-3), rel
    assert np.any(rel > 0), "the exact path should differ from the regularised one by rounding at least"


def test_bench_rollout_quick_prints_only_unless_out_is_given():
    br = _bench_rollout()
    assert br.parse_args(["--quick"]).out == ""                          # the tracked RESULTS.md untouched
    assert br.parse_args(["--quick", "--out", "q.md"]).out == "q.md"
    assert br.parse_args([]).out == os.path.join("benchmarks", "RESULTS.md")


def test_bench_rollout_only_the_default_run_writes_results_md():
    """As bench_pipeline and bench_gradient: a run with any non-default option (a custom run) only
    prints unless --out is given, so it cannot overwrite the tracked RESULTS.md by accident."""
    br = _bench_rollout()
    results = os.path.join("benchmarks", "RESULTS.md")
    for default in ([], ["--batch", *map(str, br.DEFAULT_BATCH)], ["--duration", "10", "--repeats", "3"]):
        a = br.parse_args(default)
        assert (a.kind, a.out) == ("default", results), default
    for custom in (["--batch", "8"], ["--duration", "1"], ["--dt", "5e-4"], ["--devices", str(os.cpu_count() + 1)],
                   ["--repeats", "1"], ["--numpy-batch", "8"], ["--numpy-duration", "1"], ["--no-single-device"],
                   ["--single-device-variants", "kernel", "full"], ["--no-analysis"]):
        a = br.parse_args(custom)
        assert (a.kind, a.out) == ("custom", ""), custom
        assert br.parse_args(custom + ["--out", "c.md"]).out == "c.md"        # asked for: written


def test_fused_peer_kernel_agrees_with_the_numba_peer(tmp_path):
    """bench_fused.py's C kernel (the ceiling it measures) integrates the same car as peers.py."""
    import shutil

    import pytest
    if shutil.which("gcc") is None:
        pytest.skip("no gcc")
    pytest.importorskip("numba")
    spec = importlib.util.spec_from_file_location("bench_fused", os.path.join(os.path.dirname(_BENCH), "bench_fused.py"))
    bf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bf)
    lib = bf.build(str(tmp_path))
    rng = np.random.default_rng(1)
    q = np.cumsum(rng.standard_normal((64, 301, 4)), axis=1) * 2e-4
    p = bf.params_tuple(bf.PAPER)
    s_n, x_n = bf.rk4_rollout_numba(p, q, 1e-3)
    s_c, x_c = bf.fused(lib, np.ascontiguousarray(np.transpose(q, (1, 2, 0))), bf._constants(p, q.dtype), 1e-3)
    np.testing.assert_allclose(s_c, s_n, rtol=1e-12)
    np.testing.assert_allclose(x_c, x_n, rtol=1e-9, atol=1e-15)
    assert bf.parse_args([]).out == os.path.join("benchmarks", "RESULTS.md")
    assert bf.parse_args(["--batch", "64"]).out == ""
