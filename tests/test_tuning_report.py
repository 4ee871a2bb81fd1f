"""The before/after table of a tuning run."""

import numpy as np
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


def test_the_parameters_table_has_each_tuned_scalar_before_and_after_with_its_unit():
    import jaxsusp as js

    car = js.VehicleParams.paper()
    before = (car, js.controllers.skyhook(3000.0, model=car))
    after = (car.replace(c1=800.0), js.controllers.skyhook(4175.0, model=car))
    rows = tune.parameter_rows(("c_sky", "vehicle.c1"), before, after)
    assert rows == [dict(parameter="c_sky", before=3000.0, after=4175.0, unit="N s/m"),
                    dict(parameter="vehicle.c1", before=1600.0, after=800.0, unit="N s/m")]
    md = tune.parameters_markdown(rows)
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in md.splitlines()[2:]]
    assert [(c[0], float(c[1]), float(c[2])) for c in cells] == [("c_sky", 3000.0, 4175.0), ("vehicle.c1", 1600.0, 800.0)]
    # an array leaf: one row per scalar, named as history.csv's columns
    psmc = js.controllers.psmc(car)
    rows = tune.parameter_rows(("k1", "centres"), (car, psmc), (car, psmc.replace(k1=2 * psmc.k1)))
    names = [r["parameter"] for r in rows]
    assert names[:3] == ["k1[0]", "k1[1]", "k1[2]"] and names[3] == "centres[0][0][0]" and names[-1] == "centres[2][1][4]"
    assert len(names) == 3 + 30 and [r["after"] for r in rows[:3]] == [8.0, 8.0, 8.0] and rows[0]["unit"] == "1/s"
    assert names == tune.parameter_columns({"k1": psmc.k1, "centres": psmc.centres})
    # a parameter of many scalars is one row: the RMS of its values before and after
    rows = tune.parameter_rows(("k1", "centres"), (car, psmc), (car, psmc.replace(k1=2 * psmc.k1)), max_scalars=8)
    assert [r["parameter"] for r in rows] == ["k1[0]", "k1[1]", "k1[2]", "centres (RMS of 30)"]
    np.testing.assert_allclose(rows[-1]["before"], np.sqrt(np.mean(np.square(np.asarray(psmc.centres)))))
