"""The article's comparison, reproduced: passive, Skyhook and PSMC (plus LQR and a road-holding
PSMC) on one ISO 8608 road, over many realisations in one batched call per controller.

:func:`reproduce` writes the table (CSV and Markdown), the figures matching the article's
Figures 2-12, a comfort / road-holding trade-off figure, and ``summary.md`` that checks each of the
article's claims with numbers.

Default road. The article states neither the road class nor the speed. Class C (Gd(n0) =
256e-6 m^3, the geometric mean of the class) at 20 m/s, rear wheels delayed by (a+b)/v, gives the
passive car an RMS body acceleration within 10% of the article's 0.641 m/s^2 (see ``summary.md``
and docs/findings.md#the-articles-comparison-reproduced).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import controllers, io, metrics, plots, road
from ._progress import stages
from .reproduce_config import ReproduceConfig
from .integrate import warmup_steps
from .params import VehicleParams
from .simulate import simulate, simulate_metrics
from .streaming import band_name

__all__ = ["ReproduceConfig", "reproduce", "ARTICLE", "ARTICLE_ROAD", "article_road", "article_controllers"]

#: The article's Section 4 figures (peak / RMS) for passive, Skyhook and predictive SMC.
ARTICLE = {
    "heave_acc_peak": {"passive": 2.12, "skyhook": 1.10, "psmc": 0.81},
    "heave_acc_rms": {"passive": 0.641, "skyhook": 0.319, "psmc": 0.202},
    "pitch_acc_peak": {"passive": 7.45, "skyhook": 3.94, "psmc": 2.10},
    "pitch_acc_rms": {"passive": 2.170, "skyhook": 1.247, "psmc": 0.661},
    "roll_acc_peak": {"passive": 2.69, "skyhook": 1.74, "psmc": 0.85},
    "roll_acc_rms": {"passive": 0.951, "skyhook": 0.576, "psmc": 0.322},
}

#: The road the article's values are compared on (module docstring): they apply to it only.
ARTICLE_ROAD = dict(road_class="C", speed=20.0, layout="delayed")

TABLE_METRICS = ("heave_acc_rms", "heave_acc_peak", "pitch_acc_rms", "pitch_acc_peak", "roll_acc_rms",
                 "roll_acc_peak", "heave_acc_wk_rms", "pitch_acc_we_rms", "roll_acc_we_rms",
                 "susp_defl_rms", "susp_defl_peak", "tyre_defl_rms", "tyre_defl_peak",
                 "tyre_load_ratio", "tyre_liftoff_fraction", "force_rms", "force_peak", "force_rate_rms",
                 "power_mean")
BANDS = ((0.0, 5.0), (10.0, 20.0))
#: One colour per controller in every figure of :func:`reproduce` (matplotlib's first five).
COLORS = {"passive": "C0", "skyhook": "C1", "psmc": "C2", "lqr": "C3", "psmc-roadholding": "C4"}
#: The time histories (Figures 2-9) show this long a stretch after the warm-up by default [s].
HISTORY_WINDOW = 3.0


def article_road(cfg: ReproduceConfig) -> bool:
    """Whether ``cfg`` is the article's setting, the only one its values (:data:`ARTICLE`) apply to.

    The article's road (:data:`ARTICLE_ROAD`: the same Gd(n0), speed and layout) and its ideal
    actuators (no ``actuator_tau``, or 0).

    Args:
      cfg: the settings.

    Returns:
      True on the article's setting.
    """
    return _not_the_article(cfg) is None


def _not_the_article(cfg: ReproduceConfig) -> str | None:
    """Why the article's values do not apply to ``cfg`` (one sentence), or None."""
    if not (math.isclose(road.gd_n0(cfg.road_class), road.gd_n0(ARTICLE_ROAD["road_class"]))
            and math.isclose(cfg.speed, ARTICLE_ROAD["speed"]) and cfg.layout == ARTICLE_ROAD["layout"]):
        return f"The article's values apply to {_article_road_text()} only: not shown for this road."
    if cfg.actuator_tau:
        return (f"The article's values assume ideal actuators: not shown for this run's actuators, which lag "
                f"their commands by tau = {1e3 * cfg.actuator_tau:g} ms.")
    return None


def _article_road_text() -> str:
    r = ARTICLE_ROAD
    return f"ISO 8608 class {r['road_class']} at {r['speed']:g} m/s ({r['layout']} rear wheels)"


def article_controllers(car: VehicleParams, cfg: ReproduceConfig) -> dict:
    """The compared controllers, by display name.

    Args:
      car: the car they are designed for.
      cfg: the settings (force limit, Skyhook's ``c_sky``, speed, travel, the road-holding R).

    Returns:
      ``{name: controller}`` for passive, skyhook, psmc, lqr and psmc-roadholding.
    """
    make = controllers.make
    return {
        "passive": make("passive", car),
        "skyhook": make("skyhook", car, c_sky=cfg.c_sky, ideal=True, u_max=cfg.u_max),
        "psmc": make("psmc", car, u_max=cfg.u_max),
        "lqr": make("lqr", car, u_max=cfg.u_max, speed=cfg.speed, travel=cfg.travel_limit),
        "psmc-roadholding": make("psmc", car, u_max=cfg.u_max, R=cfg.roadholding_R * 0.02 ** 2 * np.ones(4)),
    }


def _interval(v):
    v = np.asarray(v, dtype=np.float64)
    v = v[np.isfinite(v)]
    n = v.size
    mean = float(np.mean(v)) if n else math.nan
    sd = float(np.std(v, ddof=1)) if n > 1 else math.nan
    lo, hi = (np.percentile(v, [2.5, 97.5]) if n else (math.nan, math.nan))
    return dict(mean=mean, p2_5=float(lo), p97_5=float(hi), ci95_lo=mean - 1.96 * sd / math.sqrt(max(n, 1)),
                ci95_hi=mean + 1.96 * sd / math.sqrt(max(n, 1)), n=n)


def _roads(cfg: ReproduceConfig, n: int, dtype):
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.n_roads)[:n]
    gen = lambda k: road.iso8608(k, cfg.road_class, cfg.speed, cfg.duration, cfg.dt,  # noqa: E731
                                 layout=cfg.layout, dtype=dtype)
    return jax.vmap(gen)(keys)


def reproduce(out_dir: str, cfg: ReproduceConfig | None = None, *, progress: bool = True,
              allow_long: bool = False, formats=("png",), dpi: float | None = None,
              window: float | None = HISTORY_WINDOW) -> dict:
    """Run the comparison and write every artefact into ``out_dir``.

    The computation runs in JAX's default float dtype (float32 unless ``jax_enable_x64`` is on, as
    the command line turns it); ``precision`` in the results says which.

    Args:
        out_dir: the output directory (created if missing).
        cfg: the settings (default :class:`ReproduceConfig`).
        progress: show the stages on stderr.
        allow_long: run even where the work exceeds :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps.
        formats: the figures' file formats, each one of :data:`jaxsusp.io.FIGURE_FORMATS`.
        dpi: resolution of the PNG figures [dots per inch], > 0 (default: :data:`jaxsusp.plots.DPI`).
        window: the stretch the time histories (Figures 2-9) show after the warm-up [s], > 0, or
            None for the whole run.

    Returns:
        The results (also written to ``results.json``): ``config``, ``precision`` (``"float32"``
        or ``"float64"``), ``article_road``, ``table`` (per controller and metric: mean,
        percentiles, 95% interval over the roads), ``timing_s``, ``diverged`` (count per
        controller), ``bands`` (band RMS means), ``tradeoff``, ``tyre_liftoff`` and
        ``wall_time_s``.

    Raises:
        ValueError: a bad setting, format, ``dpi`` or ``window``, or
            (:class:`jaxsusp.limits.LimitError`) a run beyond the limits of
            :meth:`ReproduceConfig.check_size`, before anything runs.
    """
    # the whole comparison's work is checked here, so its rollouts below pass allow_long=True
    cfg = (cfg or ReproduceConfig()).validate().check_size(allow_long=allow_long)
    formats, dpi = io.check_figure_formats(formats), io.check_dpi(dpi)
    if window is not None and not (isinstance(window, numbers.Real) and not isinstance(window, bool)
                                   and math.isfinite(window) and window > 0):
        raise ValueError(f"window = {window!r} must be a length > 0 [s] or None (the whole run)")
    os.makedirs(out_dir, exist_ok=True)
    car = cfg.vehicle().validate(cfg.dt)
    dtype = jnp.result_type(float)
    precision = jnp.dtype(dtype).name
    ctrls = article_controllers(car, cfg)
    names = list(ctrls)
    t_start = time.perf_counter()
    per_road: dict[str, dict[str, np.ndarray]] = {}
    timing: dict[str, float] = {}
    plan = (["generate roads"] + [f"roll out {n} on {cfg.n_roads} roads" for n in names]
            + ["record histories and PSDs", "trade-off of PSMC's R", "the same with a tyre that can leave the road",
               "write table, figures, summary"])
    with stages(plan, disable=not progress) as st:
        st.next()
        q = _roads(cfg, cfg.n_roads, dtype)
        q.block_until_ready()
        for name in names:
            st.next()
            t0 = time.perf_counter()
            out = simulate_metrics(car, ctrls[name], q, cfg.dt, warmup=cfg.warmup, bands=BANDS, allow_long=True)
            per_road[name] = {k: np.asarray(v) for k, v in out.items()}
            timing[name] = time.perf_counter() - t0
        st.next()
        histories, psd = _histories_and_psd(car, ctrls, q[: cfg.n_psd], cfg)
        st.next()
        tradeoff = _tradeoff(car, cfg, q[: cfg.n_tradeoff], per_road)
        st.next()
        liftoff = _with_tyre_liftoff(car, cfg, q, per_road)
        st.next()
        table = _table(per_road, names, article=article_road(cfg))
        results = dict(config=dataclasses.asdict(cfg), precision=precision, article_road=article_road(cfg),
                       table=table, timing_s=timing,
                       diverged={n: int(np.sum(per_road[n]["diverged"])) for n in names},
                       bands={n: {band_name(s, b): _interval(per_road[n][band_name(s, b)])["mean"]
                                  for b in BANDS for s in ("heave", "pitch", "roll")} for n in names},
                       tradeoff=tradeoff, tyre_liftoff=liftoff)
        _write_table(out_dir, table, names, article=article_road(cfg), note=_not_the_article(cfg),
                     precision=precision)
        _write_figures(out_dir, histories, psd, tradeoff, cfg, formats=formats, dpi=dpi, window=window)
        per_road_rows = [dict(controller=n, realisation=i, **{k: float(per_road[n][k][i]) for k in TABLE_METRICS})
                         for n in names for i in range(cfg.n_roads)]
        io.write_csv_atomic(os.path.join(out_dir, "per_realisation.csv"), per_road_rows)
        results["wall_time_s"] = time.perf_counter() - t_start
        io.write_text_atomic(os.path.join(out_dir, "summary.md"), _summary(results, cfg, car))
        io.write_json_atomic(os.path.join(out_dir, "results.json"), results)
    return results


def _histories_and_psd(car, ctrls, q, cfg):
    """Full time histories of one realisation and Welch PSDs averaged over ``n_psd`` realisations."""
    fs = 1.0 / cfg.dt
    k0 = warmup_steps(cfg.warmup, cfg.dt)
    nperseg = int(2 ** round(math.log2(2.0 * fs)))        # ~2 s segments: 0.5 Hz resolution
    histories, psd = {}, {}
    for name, ctrl in ctrls.items():
        tr = simulate(car, ctrl, q, cfg.dt, allow_long=True)
        histories[name] = dict(t=np.asarray(tr.t), body_accel=np.asarray(tr.body_accel[0]),
                               susp=np.asarray(tr.suspension_deflection[0]),
                               tyre=np.asarray(tr.tyre_deflection[0]), u=np.asarray(tr.u[0]))
        f, pxx = metrics.welch(tr.body_accel[:, k0:, :], fs, nperseg=nperseg, axis=-2)
        psd[name] = (np.asarray(f), np.asarray(jnp.mean(pxx, axis=0)))   # (M, 3)
    return histories, psd


def _tradeoff(car, cfg, q, per_road):
    """PSMC's comfort and tyre load as R sweeps: the trade-off the article does not show."""
    T = 0.02
    R = jnp.asarray(cfg.tradeoff_R, dtype=jnp.result_type(float))[:, None, None] * T * T * jnp.ones(4)
    ctrl = controllers.make("psmc", car, u_max=cfg.u_max).replace(R=R)  # R batched: (nR, 1, 4)
    out = simulate_metrics(car, ctrl, q, cfg.dt, warmup=cfg.warmup, weighted=False, bands=(), allow_long=True)
    n = q.shape[0]
    ref = {k: float(np.nanmean(per_road["passive"][k][:n])) for k in ("heave_acc_rms", "tyre_load_ratio")}
    curve = dict(R_over_T2=list(cfg.tradeoff_R),
                 heave_ratio=[float(np.nanmean(out["heave_acc_rms"][i]) / ref["heave_acc_rms"]) for i in range(len(R))],
                 tyre_ratio=[float(np.nanmean(out["tyre_load_ratio"][i]) / ref["tyre_load_ratio"]) for i in range(len(R))],
                 tyre_load=[float(np.nanmean(out["tyre_load_ratio"][i])) for i in range(len(R))],
                 travel=[float(np.nanmax(out["susp_defl_peak"][i])) for i in range(len(R))])
    points = {name: dict(heave_ratio=float(np.nanmean(per_road[name]["heave_acc_rms"][:n]) / ref["heave_acc_rms"]),
                         tyre_ratio=float(np.nanmean(per_road[name]["tyre_load_ratio"][:n]) / ref["tyre_load_ratio"]),
                         tyre_load=float(np.nanmean(per_road[name]["tyre_load_ratio"][:n])))
              for name in per_road}
    return dict(curve=curve, points=points)


def _with_tyre_liftoff(car, cfg, q, per_road):
    """The article's three controllers again on the same roads, with the one-sided tyre
    (``VehicleParams.tyre_liftoff``): does the comparison rest on the linear tyre pulling wheels
    back onto the road? Ratios to the passive car with the same tyre, and the lift-off fractions of both."""
    one_sided = car.replace(tyre_liftoff=True)
    ctrls = {k: v for k, v in article_controllers(one_sided, cfg).items() if k in ("passive", "skyhook", "psmc")}
    means = {}
    for name, ctrl in ctrls.items():
        out = simulate_metrics(one_sided, ctrl, q, cfg.dt, warmup=cfg.warmup, bands=(), allow_long=True)
        means[name] = {k: float(np.nanmean(np.asarray(out[k]))) for k in
                       ("heave_acc_rms", "pitch_acc_rms", "roll_acc_rms", "tyre_load_ratio", "tyre_liftoff_fraction")}
    ratio = lambda src, name, k: src[name][k] / src["passive"][k]  # noqa: E731
    two = {n: {k: float(np.nanmean(per_road[n][k])) for k in means[n]} for n in means}
    return {name: dict(**{f"{a}_ratio": ratio(means, name, f"{a}_acc_rms") for a in ("heave", "pitch", "roll")},
                       **{f"{a}_ratio_two_sided": ratio(two, name, f"{a}_acc_rms") for a in ("heave", "pitch", "roll")},
                       tyre_load_ratio=means[name]["tyre_load_ratio"],
                       liftoff_fraction=means[name]["tyre_liftoff_fraction"],
                       liftoff_fraction_two_sided=two[name]["tyre_liftoff_fraction"])
            for name in means}


def _table(per_road, names, article: bool = True):
    """Rows of table.csv; the article's values only where ``article`` (on :data:`ARTICLE_ROAD`)."""
    rows = []
    for metric in TABLE_METRICS:
        base = _interval(per_road["passive"][metric])["mean"]
        for name in names:
            s = _interval(per_road[name][metric])
            art = ARTICLE.get(metric, {}) if article else {}
            key = "skyhook" if name == "skyhook" else name
            a = art.get(key)
            rows.append(dict(metric=metric, unit=metrics.SUMMARY_UNITS[metric], controller=name, **s,
                             ratio_to_passive=s["mean"] / base if base else math.nan,
                             article=a if a is not None else math.nan,
                             article_ratio=(a / art["passive"]) if a is not None else math.nan))
    return rows


#: table.md shows a ratio to passive only where passive's mean is at least this share of the
#: largest mean of the metric (a ratio to a near-zero passive value, such as a wheel off the road
#: one sample in many thousands, says nothing).
RATIO_BASELINE_SHARE = 0.01


def _write_table(out_dir, table, names, article: bool = True, note: str | None = None, *, precision: str):
    io.write_csv_atomic(os.path.join(out_dir, "table.csv"), table)
    by = {(r["metric"], r["controller"]): r for r in table}
    lines = ["| metric | unit | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for metric in TABLE_METRICS:
        top = max((abs(by[(metric, n)]["mean"]) for n in names if math.isfinite(by[(metric, n)]["mean"])),
                  default=0.0)
        meaningful = abs(by[(metric, "passive")]["mean"]) >= RATIO_BASELINE_SHARE * top > 0
        cells = []
        for name in names:
            r = by[(metric, name)]
            cell = f"{r['mean']:.4g} [{r['p2_5']:.3g}, {r['p97_5']:.3g}]"
            if name != "passive" and meaningful and r["ratio_to_passive"] == r["ratio_to_passive"]:
                cell += f" ({r['ratio_to_passive']:.2f}x)"
            elif name != "passive":
                cell += " (-)"
            if r["article"] == r["article"]:
                cell += f"; article {r['article']:g}" + (f" ({r['article_ratio']:.2f}x)" if name != "passive" else "")
            cells.append(cell)
        lines.append(f"| {metric} | {by[(metric, names[0])]['unit']} | " + " | ".join(cells) + " |")
    head = ("Mean over realisations [2.5%, 97.5%] (ratio to passive; '-' where passive's value is 0 or under "
            f"{100 * RATIO_BASELINE_SHARE:g}% of the largest)")
    head += ("; the article's value beside it." if article else
             ". " + (note or f"The article's values apply to {_article_road_text()} only: not shown for this road."))
    head += f" Computed in {precision}."
    text = head + "\n\n" + "\n".join(lines) + "\n"
    io.write_text_atomic(os.path.join(out_dir, "table.md"), text)


def _write_figures(out_dir, histories, psd, tradeoff, cfg, *, formats=("png",), dpi=None,
                   window: float | None = HISTORY_WINDOW):
    def save(fig, fname):
        io.save_figure_atomic(fig, os.path.join(out_dir, fname), formats=formats, dpi=dpi)

    names = list(histories)
    t = histories[names[0]]["t"]
    stretch = "the whole run" if window is None else f"{window:g} s after the warm-up"
    fig_specs = [
        ("fig02_heave_acceleration.png", "body_accel", 0, "heave acc.", "m/s^2"),
        ("fig03_pitch_acceleration.png", "body_accel", 1, "pitch acc.", "rad/s^2"),
        ("fig04_roll_acceleration.png", "body_accel", 2, "roll acc.", "rad/s^2"),
    ]
    for fname, key, col, label, unit in fig_specs:
        fig = plots.comparison_panels(
            t, {n: histories[n][key][:, col] for n in names}, ylabel=f"{label} [{unit}]", reference="passive",
            window=window, warmup=cfg.warmup, colors=COLORS, title=f"{label}, one realisation, {stretch}")
        save(fig, fname)
    for fname, key, side, what, unit in [
        ("fig05_suspension_deflection_left.png", "susp", (0, 2), "suspension deflection", "m"),
        ("fig06_suspension_deflection_right.png", "susp", (1, 3), "suspension deflection", "m"),
        ("fig07_tyre_deflection_left.png", "tyre", (0, 2), "tyre deflection", "m"),
        ("fig08_tyre_deflection_right.png", "tyre", (1, 3), "tyre deflection", "m")]:
        short = {"susp": "susp. defl.", "tyre": "tyre defl."}[key]     # y-labels that fit their panel
        chans = [f"{short} {plots.CORNERS[i]}" for i in side]
        series = {n: {c: histories[n][key][:, i] for c, i in zip(chans, side)} for n in names}
        fig = plots.time_histories(t, series, chans, {c: unit for c in chans}, warmup=cfg.warmup, colors=COLORS,
                                   window=window,
                                   title=f"{what}, {'left' if side[0] == 0 else 'right'} side "
                                         f"({', '.join(plots.CORNERS[i] for i in side)}), one realisation, {stretch}")
        save(fig, fname)
    active = [n for n in names if n != "passive"]
    chans = [f"U{i + 1}" for i in range(4)]
    series = {n: {c: histories[n]["u"][:, i] for i, c in enumerate(chans)} for n in active}
    fig = plots.time_histories(t, series, chans, {c: "N" for c in chans}, warmup=cfg.warmup, colors=COLORS,
                               window=window, title=f"actuator forces (U1 FL, U2 FR, U3 RL, U4 RR), one "
                                                    f"realisation, {stretch}")
    save(fig, "fig09_actuator_forces.png")
    for i, (fname, label, unit) in enumerate([
            ("fig10_heave_psd.png", "heave acc. PSD", "(m/s^2)^2/Hz"),
            ("fig11_pitch_psd.png", "pitch acc. PSD", "(rad/s^2)^2/Hz"),
            ("fig12_roll_psd.png", "roll acc. PSD", "(rad/s^2)^2/Hz")]):
        f = psd[names[0]][0]
        fig = plots.psd_comparison(f, {n: psd[n][1][:, i] for n in names}, bands=BANDS,
                                   ylabel=f"{label} [{unit}]", title=f"{label}, mean of {cfg.n_psd} realisations",
                                   xlim=(0.0, 30.0), colors=COLORS)
        save(fig, fname)
    fig = plots.tradeoff(tradeoff["curve"]["tyre_load"], tradeoff["curve"]["heave_ratio"],
                         labels=[f"R={r:g} T^2" for r in tradeoff["curve"]["R_over_T2"]],
                         points={n: (p["tyre_load"], p["heave_ratio"]) for n, p in tradeoff["points"].items()},
                         xlabel="RMS dynamic tyre load / static load", ylabel="RMS heave acc. / passive",
                         title="comfort against road holding: PSMC as R varies", xline=1.0 / 3.0,
                         curve_label="psmc, R swept", curve_color="0.3", colors=COLORS)
    save(fig, "tradeoff_comfort_tyre_load.png")


def _summary(results, cfg, car: VehicleParams | None = None) -> str:
    table = {(r["metric"], r["controller"]): r for r in results["table"]}
    get = lambda m, c: table[(m, c)]["mean"]  # noqa: E731
    on_article_road = article_road(cfg)
    one_sided = bool(car is not None and car.tyre_liftoff)
    lines = ["# Reproduction of the article's comparison", ""]
    if not on_article_road and cfg.actuator_tau and _not_the_article(
            dataclasses.replace(cfg, actuator_tau=None)) is None:
        lines += [f"**The article's values assume ideal actuators.** This run's actuators lag their commands by "
                  f"tau = {1e3 * cfg.actuator_tau:g} ms (a first-order lag, `VehicleParams.actuator_tau`; "
                  "PSMC and LQR are designed for it, Skyhook is not told of it), so they are not compared here: the claims below compare the "
                  "controllers with each other.", ""]
    elif not on_article_road:
        lines += [f"**The article's values apply to {_article_road_text()} only.** This road differs, so "
                  "they are not compared here: the claims below compare the controllers with each other "
                  "(that comparison can be made on any road).", ""]
    gd = road.gd_n0(cfg.road_class)
    lines += [f"Road: ISO 8608 class {cfg.road_class} (Gd(n0) = {gd:.3g} m^3), {cfg.speed:g} m/s, "
              f"{cfg.layout} rear wheels, {cfg.n_roads} realisations of {cfg.duration:g} s "
              f"(first {cfg.warmup:g} s dropped), dt = {cfg.dt:g} s, computed in {results['precision']}. "
              f"Active controllers limited to "
              f"{cfg.u_max:g} N" + (f", actuators lagging by tau = {1e3 * cfg.actuator_tau:g} ms"
                                    if cfg.actuator_tau else "") + f". Skyhook: the ideal form (the actuator also cancels c1) with c_sky = "
              f"{cfg.c_sky:g} N s/m; the add-on form barely improves on passive (see docs/findings.md).", ""]
    p = get("heave_acc_rms", "passive")
    if on_article_road:
        lines += [f"Passive RMS body acceleration: {p:.3f} m/s^2 against the article's 0.641 "
                  f"({100 * (p / 0.641 - 1):+.1f}%, {'within' if abs(p / 0.641 - 1) <= 0.1 else 'outside'} 10%).",
                  ""]
    lines += ["## The article's claims", ""]
    for axis in ("heave", "pitch", "roll"):
        for kind in ("rms", "peak"):
            m = f"{axis}_acc_{kind}"
            a, b, c = get(m, "passive"), get(m, "skyhook"), get(m, "psmc")
            ok = a > b > c
            art = ARTICLE[m]
            versus = (f"; article {art['skyhook'] / art['passive']:.2f}, {art['psmc'] / art['passive']:.2f}"
                      if on_article_road else "")
            lines.append(f"- {'HOLDS' if ok else 'FAILS'}: passive > Skyhook > PSMC in {kind.upper()} {axis} "
                         f"acceleration: {a:.3g} > {b:.3g} > {c:.3g} (ratios {b / a:.2f}, {c / a:.2f}{versus})")
    bands = results["bands"]
    for axis in ("heave", "pitch", "roll"):
        hi = band_name(axis, (10.0, 20.0))
        lo = band_name(axis, (0.0, 5.0))
        ok_hi = bands["psmc"][hi] < bands["skyhook"][hi]
        ok_lo = bands["skyhook"][lo] < bands["psmc"][lo]
        lines.append(f"- {'HOLDS' if ok_hi else 'FAILS'}: PSMC better than Skyhook at 10-20 Hz ({axis}): band RMS "
                     f"{bands['psmc'][hi]:.3g} vs {bands['skyhook'][hi]:.3g}")
        lines.append(f"- {'HOLDS' if ok_lo else 'FAILS'}: Skyhook better than PSMC at 0-5 Hz ({axis}): band RMS "
                     f"{bands['skyhook'][lo]:.3g} vs {bands['psmc'][lo]:.3g}")
    for m, what in (("susp_defl_rms", "RMS suspension deflection"), ("tyre_defl_rms", "RMS tyre deflection")):
        a, c = get(m, "passive"), get(m, "psmc")
        lines.append(f"- {'HOLDS' if c < a else 'FAILS'}: PSMC improves {what}: {c:.3g} m vs passive {a:.3g} m "
                     f"({c / a:.2f}x)")
    lines += ["", "## What the article does not show", ""]
    names = sorted({r["controller"] for r in results["table"]}, key=list(results["timing_s"]).index)
    for name in names:
        lines.append(f"- {name}: RMS dynamic tyre load {get('tyre_load_ratio', name):.3f} of static "
                     f"({get('tyre_load_ratio', name) / get('tyre_load_ratio', 'passive'):.2f}x passive; "
                     f"road-holding criterion < 0.333), peak travel {table[('susp_defl_peak', name)]['p97_5']:.3f} m "
                     f"(97.5th percentile; limit {cfg.travel_limit:g} m), RMS force {get('force_rms', name):.0f} N, "
                     f"RMS force rate {get('force_rate_rms', name) / 1e3:.0f} kN/s"
                     + ((f"; a wheel is off the road {100 * get('tyre_liftoff_fraction', name):.2g} % of the time "
                         "(worst corner)" if one_sided else
                         f"; a wheel would leave the road {100 * get('tyre_liftoff_fraction', name):.2g} % of the time "
                         "(worst corner; the model's two-sided tyre keeps pulling it down)")
                        if get('tyre_liftoff_fraction', name) > 0 else "")
                     + (f", {results['diverged'][name]} diverged" if results['diverged'][name] else ""))
    lift = results["tyre_liftoff"]
    if one_sided:
        lines += ["", "This car's tyre can leave the road (`VehicleParams(tyre_liftoff=True)`), unlike the article's "
                  "linear two-sided one: the figures above count the time a wheel is in the air."]
    else:
        lines += ["", "The model's tyre is linear and two-sided (as the article's): it pulls a wheel back onto the "
                  "road where a real one would leave it. Run again with a tyre that can leave the road "
                  "(`VehicleParams(tyre_liftoff=True)`, same roads): "
                  + "; ".join(f"{n}: RMS heave / pitch / roll {v['heave_ratio']:.2f} / {v['pitch_ratio']:.2f} / "
                              f"{v['roll_ratio']:.2f} of passive (two-sided {v['heave_ratio_two_sided']:.2f} / "
                              f"{v['pitch_ratio_two_sided']:.2f} / {v['roll_ratio_two_sided']:.2f}), a wheel off the "
                              f"road {100 * v['liftoff_fraction']:.2g} % of the time"
                              for n, v in lift.items() if n != "passive") + "."]
    curve = results["tradeoff"]["curve"]
    lines += ["", "PSMC's R trades comfort for road holding along one curve "
              "(tradeoff_comfort_tyre_load.png): "
              + "; ".join(f"R = {r:g} T^2: heave {h:.2f}x at tyre load {t:.2f}x"
                          for r, h, t in zip(curve["R_over_T2"], curve["heave_ratio"], curve["tyre_ratio"])) + "."]
    if on_article_road:
        lines += _not_reached(get, cfg)
    lines += ["", f"Wall time of this run: {results['wall_time_s']:.0f} s "
              f"(roll-outs: " + ", ".join(f"{n} {t:.1f} s" for n, t in results["timing_s"].items()) + ")."]
    return "\n".join(lines) + "\n"


def _not_reached(get, cfg) -> list[str]:
    """The article's numbers that this model does not reach (on :data:`ARTICLE_ROAD` only)."""
    lines = ["", "## Not reached, and why", ""]
    ratios = [get(f"{a}_acc_rms", "psmc") / get(f"{a}_acc_rms", "passive") for a in ("heave", "pitch", "roll")]
    lines.append(f"- The article's PSMC/passive RMS ratios 0.32 / 0.30 / 0.34 are not reached: here "
                 f"{ratios[0]:.2f} / {ratios[1]:.2f} / {ratios[2]:.2f} within the {cfg.u_max:g} N force limit. "
                 f"Cancelling the suspension forces on the body removes the damping of wheel hop, so comfort "
                 f"is bought with tyre load; the article never reports tyre load.")
    pp = get("pitch_acc_rms", "passive") / get("heave_acc_rms", "passive")
    rr = get("roll_acc_rms", "passive") / get("heave_acc_rms", "passive")
    lines.append(f"- The article's passive pitch and roll figures (2.17 and 0.951 rad/s^2, ratios 3.4 and 1.5 to "
                 f"heave) cannot both come from this model with Table 1's parameters: here pitch/heave is "
                 f"{pp:.2f} and roll/heave {rr:.2f}. Only the ratios to passive are comparable.")
    return lines
