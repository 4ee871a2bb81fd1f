"""jaxsusp.reproduce's table, summary and figures, from made-up results (no simulation)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from jaxsusp import VehicleParams, reproduce as rp
from jaxsusp.streaming import band_name
from errors import raises_naming

NAMES = ("passive", "skyhook", "psmc", "lqr", "psmc-roadholding")


def _per_road(n=4, seed=0):
    rng = np.random.default_rng(seed)
    scale = {"passive": 1.0, "skyhook": 0.5, "psmc": 0.4, "lqr": 0.8, "psmc-roadholding": 0.7}
    out = {}
    for name in NAMES:
        d = {m: scale[name] * (1.0 + 0.05 * rng.standard_normal(n)) for m in rp.TABLE_METRICS}
        # passive: no force; a wheel off the road once in a long while
        for m in ("force_rms", "force_peak", "force_rate_rms", "power_mean"):
            d[m] = np.zeros(n) if name == "passive" else d[m] * 1e3
        d["tyre_liftoff_fraction"] = np.full(n, 4e-5 if name == "passive" else 0.05 * scale[name])
        out[name] = d
    return out


def _results(cfg, per_road):
    table = rp._table(per_road, list(NAMES), article=rp.article_road(cfg))
    bands = {n: {band_name(a, b): 0.1 * (i + 1) for a in ("heave", "pitch", "roll") for b in rp.BANDS}
             for i, n in enumerate(NAMES)}
    curve = dict(R_over_T2=[0.1, 1.0], heave_ratio=[0.4, 0.5], tyre_ratio=[2.0, 1.5], tyre_load=[0.5, 0.4],
                 travel=[0.05, 0.04])
    lift = {n: dict(heave_ratio=0.5, pitch_ratio=0.5, roll_ratio=0.5, heave_ratio_two_sided=0.5,
                    pitch_ratio_two_sided=0.5, roll_ratio_two_sided=0.5, tyre_load_ratio=0.3,
                    liftoff_fraction=0.01, liftoff_fraction_two_sided=0.02) for n in ("passive", "skyhook", "psmc")}
    return dict(config=dataclasses.asdict(cfg), precision="float32", table=table, timing_s={n: 1.0 for n in NAMES},
                diverged={n: 0 for n in NAMES}, bands=bands, tradeoff=dict(curve=curve, points={}),
                tyre_liftoff=lift, wall_time_s=1.0)


ARTICLE_CFG = rp.ReproduceConfig(n_roads=4, n_psd=2, n_tradeoff=2)


@pytest.mark.parametrize("changes", [dict(road_class="A"), dict(speed=10.0), dict(road_class=1e-4),
                                     dict(layout="independent")])
def test_the_articles_values_are_left_out_on_another_road(changes, tmp_path):
    cfg = dataclasses.replace(ARTICLE_CFG, **changes)
    assert not rp.article_road(cfg)
    res = _results(cfg, _per_road())
    assert all(r["article"] != r["article"] for r in res["table"])          # NaN: none compared
    rp._write_table(str(tmp_path), res["table"], list(NAMES), article=False, precision="float32")
    md = (tmp_path / "table.md").read_text()
    assert "article 0.641" not in md and "article " not in md.split("\n", 1)[1]
    assert "Computed in float32." in md.split("\n", 1)[0]          # the printed table says its precision
    assert "apply to ISO 8608 class C at 20 m/s (delayed rear wheels) only" in md
    text = rp._summary(res, cfg)
    assert "computed in float32" in text
    first = text.split("\n\n")[1]
    assert "article's values apply to ISO 8608 class C at 20 m/s" in first and "only" in first
    assert "0.641" not in text and "outside 10%" not in text and "within 10%" not in text
    assert "Not reached" not in text and "0.32 / 0.30 / 0.34" not in text and "; article" not in text
    # the comparisons between controllers stay
    assert text.count("HOLDS: passive > Skyhook > PSMC") == 6
    assert "PSMC better than Skyhook at 10-20 Hz" in text


def test_the_articles_values_are_compared_on_its_road(tmp_path):
    for cfg in (ARTICLE_CFG, dataclasses.replace(ARTICLE_CFG, road_class=256e-6, duration=4.0, seed=3)):
        assert rp.article_road(cfg)
        res = _results(cfg, _per_road())
        row = next(r for r in res["table"] if r["metric"] == "heave_acc_rms" and r["controller"] == "passive")
        assert row["article"] == 0.641
        rp._write_table(str(tmp_path), res["table"], list(NAMES), article=True, precision="float64")
        assert "article 0.641" in (tmp_path / "table.md").read_text()
        text = rp._summary(res, cfg)
        assert "against the article's 0.641" in text and "; article 0.50, 0.32)" in text
        assert "Not reached" in text and "apply to ISO 8608" not in text


def test_table_shows_ratios_only_against_a_meaningful_passive_value(tmp_path):
    res = _results(ARTICLE_CFG, _per_road())
    rp._write_table(str(tmp_path), res["table"], list(NAMES), precision="float64")
    rows = {line.split(" | ")[0].lstrip("| "): line for line in (tmp_path / "table.md").read_text().splitlines()}
    # passive's lift-off fraction is 4e-5 against up to 0.025: no 625x ratio
    assert "x)" not in rows["tyre_liftoff_fraction"] and rows["tyre_liftoff_fraction"].count("(-)") == 4
    assert "x)" not in rows["force_rms"] and rows["force_rms"].count("(-)") == 4     # passive force is 0
    assert rows["heave_acc_rms"].count("x)") == 4 + 2                  # a real baseline (+ 2 article ratios)
    # table.csv keeps the numbers
    csv = (tmp_path / "table.csv").read_text()
    assert "tyre_liftoff_fraction" in csv


def test_summary_words_the_lift_off_by_the_cars_tyre():
    res = _results(ARTICLE_CFG, _per_road())
    two = rp._summary(res, ARTICLE_CFG, VehicleParams.paper())
    assert "two-sided tyre keeps pulling it down" in two
    one = rp._summary(res, ARTICLE_CFG, VehicleParams.paper().replace(tyre_liftoff=True))
    assert "keeps pulling" not in one and "two-sided (as the article's)" not in one
    assert "a wheel is off the road 2.5 % of the time (worst corner)" in one


# ------------------------------------------------------------------------------------- figures


def _figures(monkeypatch, tmp_path, warmup=2.0, duration=8.0, saved=None, **options):
    """The figures _write_figures draws from made-up histories, by file name (not saved; ``saved``
    collects the options each would be saved with)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    figs = {}

    def keep(fig, path, **kw):
        FigureCanvasAgg(fig)
        figs[path.rsplit("/", 1)[-1]] = fig
        if saved is not None:
            saved[path.rsplit("/", 1)[-1]] = kw

    monkeypatch.setattr(rp.io, "save_figure_atomic", keep)
    dt = 1e-2
    t = np.arange(0.0, duration + dt / 2, dt)
    rng = np.random.default_rng(0)
    hist = {n: dict(t=t, body_accel=rng.standard_normal((t.size, 3)), susp=0.01 * rng.standard_normal((t.size, 4)),
                    tyre=1e-3 * rng.standard_normal((t.size, 4)),
                    u=np.zeros((t.size, 4)) if n == "passive" else 1e3 * rng.standard_normal((t.size, 4)))
            for n in NAMES}
    f = np.linspace(0.0, 50.0, 101)
    psd = {n: (f, np.exp(-f)[:, None] * np.ones(3)) for n in NAMES}
    points = {n: dict(tyre_load=0.1 * i + 0.2, heave_ratio=1.0 - 0.1 * i) for i, n in enumerate(NAMES)}
    tradeoff = dict(curve=dict(R_over_T2=[0.1, 1.0], heave_ratio=[0.5, 0.6], tyre_load=[0.5, 0.4]), points=points)
    cfg = dataclasses.replace(ARTICLE_CFG, warmup=warmup, duration=duration, dt=dt)
    rp._write_figures(str(tmp_path), hist, psd, tradeoff, cfg, **options)
    return figs


def _colors(ax):
    from matplotlib.colors import to_hex

    return {ln.get_label(): to_hex(ln.get_color()) for ln in ax.get_lines() if ln.get_label() in NAMES}


def test_every_figure_gives_a_controller_the_same_colour(monkeypatch, tmp_path):
    from matplotlib.colors import to_hex

    figs = _figures(monkeypatch, tmp_path)
    want = {n: to_hex(c) for n, c in rp.COLORS.items()}
    assert len(set(want.values())) == len(NAMES)
    seen = {}
    for name, fig in figs.items():
        for ax in fig.axes:
            for label, color in _colors(ax).items():
                seen.setdefault(label, set()).add(color)
                assert color == want[label], (name, label, color)
    # fig09 has no passive car, and the others keep their colours there
    assert set(_colors(figs["fig09_actuator_forces.png"].axes[0])) == set(NAMES) - {"passive"}
    assert all(len(c) == 1 for c in seen.values()) and set(seen) == set(NAMES)
    # the R sweep of PSMC is not drawn in the passive car's blue
    curve = figs["tradeoff_comfort_tyre_load.png"].axes[0].get_lines()[0]
    assert to_hex(curve.get_color()) not in want.values()


@pytest.mark.slow
def test_time_histories_show_every_controller_in_a_short_window(monkeypatch, tmp_path):
    figs = _figures(monkeypatch, tmp_path)
    for name in ("fig02_heave_acceleration.png", "fig03_pitch_acceleration.png", "fig04_roll_acceleration.png"):
        axes = figs[name].axes
        assert [ax.get_title(loc="left") for ax in axes] == list(NAMES)          # one panel each
        for ax in axes:
            assert ax.get_xlim() == pytest.approx((2.0, 2.0 + rp.HISTORY_WINDOW))   # after the warm-up
            assert all(np.min(ln.get_xdata()) >= 2.0 - 1e-9 for ln in ax.get_lines())
    for name in ("fig05_suspension_deflection_left.png", "fig07_tyre_deflection_left.png", "fig09_actuator_forces.png"):
        for ax in figs[name].axes:        # overlaid controllers: the same short window keeps them readable
            assert ax.get_xlim() == pytest.approx((2.0, 2.0 + rp.HISTORY_WINDOW)), name
            assert all(np.min(ln.get_xdata()) >= 2.0 - 1e-9 for ln in ax.get_lines())
    short = _figures(monkeypatch, tmp_path, warmup=1.0, duration=2.5)["fig02_heave_acceleration.png"]
    assert short.axes[0].get_xlim() == pytest.approx((1.0, 2.5))                  # clipped to the run


@pytest.mark.slow
def test_every_figure_is_saved_in_the_formats_asked_and_the_window_can_be_the_whole_run(monkeypatch, tmp_path):
    saved = {}
    figs = _figures(monkeypatch, tmp_path, saved=saved, formats=("png", "pdf"), dpi=300, window=None)
    assert len(saved) == 12 and all(kw == dict(formats=("png", "pdf"), dpi=300) for kw in saved.values())
    for name in ("fig02_heave_acceleration.png", "fig05_suspension_deflection_left.png", "fig09_actuator_forces.png"):
        assert figs[name].axes[-1].get_xlim() == pytest.approx((0.0, 8.0)), name
    with raises_naming(ValueError, "window", "-1"):
        rp.reproduce(str(tmp_path / "never"), ARTICLE_CFG, window=-1.0, progress=False)
    with raises_naming(ValueError, "formats", "'tiff'"):
        rp.reproduce(str(tmp_path / "never"), ARTICLE_CFG, formats=("tiff",), progress=False)
    assert not (tmp_path / "never").exists()


@pytest.mark.slow
def test_deflection_figures_labels_do_not_collide(monkeypatch, tmp_path):
    figs = _figures(monkeypatch, tmp_path)
    for name in ("fig05_suspension_deflection_left.png", "fig06_suspension_deflection_right.png",
                 "fig07_tyre_deflection_left.png", "fig08_tyre_deflection_right.png", "fig09_actuator_forces.png"):
        fig = figs[name]
        renderer = fig.canvas.get_renderer()
        fig.draw(renderer)
        boxes = [ax.yaxis.label.get_window_extent(renderer) for ax in fig.axes]
        for ax, box in zip(fig.axes, boxes):       # each label within the height of its own panel
            panel = ax.get_window_extent(renderer)
            assert panel.y0 - 1 <= box.y0 and box.y1 <= panel.y1 + 1, (name, ax.get_ylabel())
        for a, b in zip(boxes, boxes[1:]):
            assert not a.overlaps(b), name


def test_the_articles_values_are_left_out_with_lagging_actuators(tmp_path):
    cfg = dataclasses.replace(ARTICLE_CFG, actuator_tau=0.01)
    assert not rp.article_road(cfg) and rp.article_road(dataclasses.replace(cfg, actuator_tau=0.0))
    assert float(cfg.vehicle().actuator_tau) == 0.01 and ARTICLE_CFG.vehicle().actuator_tau is None
    res = _results(cfg, _per_road())
    assert all(r["article"] != r["article"] for r in res["table"])
    rp._write_table(str(tmp_path), res["table"], list(NAMES), article=False, note=rp._not_the_article(cfg),
                    precision="float64")
    md = (tmp_path / "table.md").read_text()
    assert "assume ideal actuators: not shown for this run's actuators, which lag their commands by tau = 10 ms" in md
    text = rp._summary(res, cfg)
    assert "**The article's values assume ideal actuators.**" in text.split("\n\n")[1]
    assert "actuators lagging by tau = 10 ms" in text and "0.641" not in text


@pytest.mark.parametrize("tau, names", [(-0.01, ("actuator_tau", "-0.01")),
                                        (5e-4, ("actuator_tau", "0.0005", "dt = 0.001"))])
def test_reproduce_config_refuses_a_bad_actuator_lag(tau, names):
    with raises_naming(ValueError, *names):
        dataclasses.replace(ARTICLE_CFG, actuator_tau=tau).validate()
