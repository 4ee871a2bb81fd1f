"""The before/after table of a tuning run."""

import pytest

from jaxsusp import tune


def test_before_after_shows_the_smoothing_floor_as_zero_without_a_ratio():
    before = dict(loss=2.39, heave_acc_wk_rms=0.5992, pitch_acc_we_rms=0.1, roll_acc_we_rms=0.2, heave_acc_rms=0.64,
                  pitch_acc_rms=0.76, roll_acc_rms=1.7, susp_defl_peak=0.035, tyre_load_ratio=0.26, force_rms=0.0,
                  force_rate_rms=0.0, travel_excess_rms=1e-15)                       # sqrt(0 + 1e-30): no excess at all
    after = dict(before, loss=1.821, force_rms=166.7, travel_excess_rms=1.0000000000000002e-15)
    rows = {r["metric"]: r for r in tune.before_after_rows(before, after, travel_limit=0.08)}
    assert list(rows) == list(tune.BEFORE_AFTER_METRICS)
    assert rows["travel_excess_rms"] == dict(metric="travel_excess_rms", before=0.0, after=0.0, ratio=None)
    assert rows["force_rms"]["ratio"] is None and rows["loss"]["ratio"] == pytest.approx(1.821 / 2.39)
    # a real excess stays
    real = tune.before_after_rows(before, dict(after, travel_excess_rms=2e-3), travel_limit=0.08)[-1]
    assert real["after"] == 2e-3 and real["before"] == 0.0 and real["ratio"] is None
    md = tune.before_after_markdown(list(rows.values()))
    assert "| travel_excess_rms | 0 | 0 | - |" in md and "1e-15" not in md
    assert md.splitlines()[1] == "| --- | ---: | ---: | ---: |"           # '-' keeps the column numeric
