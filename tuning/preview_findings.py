"""The preview front's answer, measured on held-out roads.

From the output folder of ``jaxsusp tune tuning/pareto_preview.toml --pareto --out DIR`` (finished or
partly finished), for each family of the recipe the best finished point at tyre load <= 1/3: the
point of lowest validation comfort (the front's own ISO-weighted ratio) among those whose validation
tyre load, peak travel and RMS force rate are within the recipe's bounds. Each is re-evaluated on
held-out roads (``--roads`` realisations of ``--duration`` s from ``--seed``, a key the tuning never
drew from) of class C at 20 m/s, the front's roads: the unweighted RMS heave / pitch / roll
accelerations over the passive car's on the same roads and their mean, the ISO 2631 weighted ones'
mean, the tyre load, peak travel, peak force and RMS force rate, and whether every limit holds.

Then the carry-over: the best point of each policy family (its 1/3 point where none is within the
bounds, marked so) and the best preview LQR point (within the limits on the held-out roads where one
is) on classes B and D at 20 m/s and on class C at 10 and 30 m/s, which they were not trained on. A previewing controller is designed for
the front's speed (its horizons, its road model, the policy's tap spacing in periods); off that
speed it is shown twice: *as trained* (unchanged: the engine hands what its horizon reaches at the
road's speed, zeros beyond the sensor) and *redesigned* at the road's speed with the tuned weights
(preview LQR: the same cost weights; the policy: the same network, its taps placed for that speed
where their number is unchanged).

    python3 tuning/preview_findings.py runs/pareto_preview [--recipe tuning/pareto_preview.toml]
        [--bounds 0.25 0.3333333 0.45] [--roads 64] [--duration 10] [--seed 1001] [--log FILE ...]
        [--out DIR]

Last, each policy beside the LQR that sees the same road (none; the wheelbase and 5 m ahead) at
every bound of the front, on the same held-out roads.

With ``--out``, writes ``best_points.csv``, ``carry_over.csv``, ``same_information.csv`` and
``preview_findings.md`` there
(atomically), and ``evaluations.json``, the metrics measured so far (a rerun measures only what is new);
the markdown is printed either way. ``--log`` reads the wall time of each point from
the front command's progress output (its stderr), the longest time seen per point.
"""

import argparse
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
if os.path.isdir(os.path.join(HERE, os.pardir, "jaxsusp")):      # this checkout's jaxsusp, not an installed one
    sys.path.insert(0, os.path.dirname(HERE))
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import jaxsusp as js  # noqa: E402
from jaxsusp import io, pareto, tune  # noqa: E402
from jaxsusp.controllers import make  # noqa: E402

#: the article's PSMC ratios to passive (heave, pitch, roll)
ARTICLE = (0.32, 0.30, 0.34)
#: the road-holding criterion of the headline
TYRE_BOUND = 1.0 / 3.0
#: the front's roads, and the conditions of the carry-over (road class, speed [m/s])
NOMINAL = ("C", 20.0)
CARRY_OVER = (("B", 20.0), ("D", 20.0), ("C", 10.0), ("C", 30.0))
#: the families whose best points are carried over
CARRIED = ("policy", "policy_5m", "preview_lqr")
#: (the LQR, the policy) pairs that see the same road: compared at every bound
SAME_INFORMATION = (("lqr", "policy"), ("preview_lqr_5m", "policy_5m"))
_AXES = (("heave", "heave_acc_rms", "heave_acc_wk_rms"), ("pitch", "pitch_acc_rms", "pitch_acc_we_rms"),
         ("roll", "roll_acc_rms", "roll_acc_we_rms"))
_STAGE = re.compile(r"\] tune (\S+) at tyre-load bound (\S+) \.\.\. ([0-9.]+) s")


def wall_times(logs) -> dict:
    """``{(family, bound text): seconds}``: the longest time each point's stage took in the logs."""
    out = {}
    for path in logs or ():
        with open(path, encoding="utf-8", errors="replace") as f:
            text = f.read().replace("\r", "\n")
        for family, bound, seconds in _STAGE.findall(text):
            key = (family, f"{float(bound):g}")
            out[key] = max(out.get(key, 0.0), float(seconds))
    return out


def within(row: dict, loss) -> bool:
    """A front row within 1/3 tyre load, the travel limit and the force-rate bound (its validation roads)."""
    rate = loss.force_rate_limit if loss.force_rate else np.inf
    return (row["tyre_load_ratio"] <= TYRE_BOUND + 1e-9 and row["travel_peak"] <= loss.travel_limit
            and row["force_rate_rms"] <= rate)


def finished_points(recipe: dict, front_dir: str, bounds) -> dict:
    """``{family: [point, ...]}`` of :func:`jaxsusp.pareto.load_point`, each with its ``bound``; None where none."""
    families = pareto.front_settings(recipe)["families"]
    out = {}
    for family in families:
        points = []
        for b in bounds:
            p = pareto.load_point(recipe, front_dir, family, b)
            if p is not None:
                points.append(dict(p, bound=float(b)))
        out[family] = points
    return out


def best_point(points: list, loss):
    """The point of lowest validation comfort among those :func:`within` the bounds, or None."""
    ok = [p for p in points if within(p["row"], loss)]
    return min(ok, key=lambda p: p["row"]["comfort_ratio"]) if ok else None


class Evaluator:
    """Metrics of a (car, controller) on held-out roads of a road class and speed, and its passive car's."""

    def __init__(self, recipe: dict, n_roads: int, duration: float, warmup: float, seed: int,
                 cache_path: str | None = None):
        self.dt, self.loss = float(recipe["roads"]["dt"]), recipe["loss"]
        self.n, self.duration, self.warmup, self.seed = n_roads, duration, warmup, seed
        self.key = jax.random.fold_in(jax.random.PRNGKey(seed), 0x484F4C44)     # the tuning never folds this
        self.car = js.config.vehicle_from_table(recipe.get("vehicle", {}))
        self._passive = {}
        # metrics already measured (keyed by the pair's digest and the roads): a rerun measures only new points
        self.cache_path = cache_path
        self.cache = io.read_json(cache_path, expect=dict) if cache_path and os.path.exists(cache_path) else {}

    def stream(self, road_class: str, speed: float):
        keys = jax.random.split(self.key, self.n)
        return js.road.iso8608_stream(keys, road_class, speed, self.duration, self.dt,
                                      wheelbase=float(self.car.a + self.car.b))

    def metrics(self, car, controller, road_class: str, speed: float) -> dict:
        key = (f"{tune.digest((car, controller))} {road_class} {speed:g} m/s {self.n} x {self.duration:g} s "
               f"warmup {self.warmup:g} seed {self.seed}")
        if key not in self.cache:
            self.cache[key] = self._measure(car, controller, road_class, speed)
            if self.cache_path:
                io.write_json_atomic(self.cache_path, self.cache)
        return self.cache[key]

    def _measure(self, car, controller, road_class: str, speed: float) -> dict:
        m = js.simulate_metrics(car, controller, self.stream(road_class, speed), self.dt, warmup=self.warmup,
                                bands=(), travel_limit=self.loss.travel_limit, force_limit=self.loss.force_limit,
                                allow_long=True)
        return {k: float(np.mean(np.asarray(v))) for k, v in m.items() if k != "engine"}

    def ratios(self, car, controller, road_class: str, speed: float) -> dict:
        """Ratios to passive (unweighted and ISO-weighted), tyre load, travel, force and whether all limits hold."""
        cell = (road_class, speed)
        if cell not in self._passive:
            self._passive[cell] = self.metrics(self.car, js.controllers.passive(), road_class, speed)
        ref, m = self._passive[cell], self.metrics(car, controller, road_class, speed)
        out = {}
        for axis, plain, weighted in _AXES:
            out[f"{axis}_ratio"] = m[plain] / ref[plain]
            out[f"{axis}_iso_ratio"] = m[weighted] / ref[weighted]
        out["comfort"] = float(np.mean([out[f"{a}_ratio"] for a, _, _ in _AXES]))
        out["comfort_iso"] = float(np.mean([out[f"{a}_iso_ratio"] for a, _, _ in _AXES]))
        rate = self.loss.force_rate_limit if self.loss.force_rate else np.inf
        out.update(tyre_load_ratio=m["tyre_load_ratio"], travel_peak=m["susp_defl_peak"], force_peak=m["force_peak"],
                   force_rate_rms=m["force_rate_rms"], passive_tyre_load_ratio=ref["tyre_load_ratio"])
        out["within_limits"] = bool(m["tyre_load_ratio"] <= TYRE_BOUND and m["susp_defl_peak"] <= self.loss.travel_limit
                                    and m["force_peak"] <= self.loss.force_limit * (1 + 1e-9)
                                    and m["force_rate_rms"] <= rate)
        return out


def redesigned(family: str, car, controller, speed: float, dt: float):
    """A previewing controller designed for ``speed`` with the tuned weights, or None where it cannot be."""
    options = dict(pareto.PARETO_FAMILIES[family].options, speed=speed, dt=dt)
    kind = pareto.PARETO_FAMILIES[family].kind
    fresh = make(kind, car, **options)
    if kind == "preview_lqr":
        return fresh.replace(w_acc=controller.w_acc, w_defl=controller.w_defl, w_tyre=controller.w_tyre,
                             w_force=controller.w_force)
    if kind == "policy" and np.shape(fresh.weights) == np.shape(controller.weights):
        return fresh.replace(weights=controller.weights)
    return None


def previewing(family: str) -> bool:
    options = pareto.PARETO_FAMILIES[family].options
    return bool(options.get("lookahead") or options.get("wheelbase"))


def findings(front_dir: str, recipe_path: str, bounds, n_roads: int, duration: float, warmup: float, seed: int,
             logs=None, cache_path=None):
    """The tables of the module docstring: ``(best rows, carry-over rows, same-information rows, markdown)``."""
    recipe = tune.load_recipe(recipe_path)
    loss, dt = recipe["loss"], float(recipe["roads"]["dt"])
    times = wall_times(logs)
    ev = Evaluator(recipe, n_roads, duration, warmup, seed, cache_path)
    points = finished_points(recipe, front_dir, bounds)
    best_rows, best = [], {}
    for family, pts in points.items():
        p = best_point(pts, loss)
        row = dict(family=family, finished_bounds=" ".join(f"{q['bound']:g}" for q in pts) or "none")
        if p is None:
            row["status"] = "not yet run" if not pts else "no finished point within the bounds"
            best_rows.append(row)
            continue
        best[family] = p
        r = p["row"]
        row.update(status="measured", bound=p["bound"], val_comfort_iso=r["comfort_ratio"],
                   val_tyre_load_ratio=r["tyre_load_ratio"],
                   wall_s=times.get((family, f"{p['bound']:g}")),
                   **ev.ratios(p["vehicle"], p["controller"], *NOMINAL))
        best_rows.append(row)
    carried = []                                  # (family, point, why it is the one carried over)
    for family in CARRIED[:2]:
        third = [q for q in points.get(family, ()) if abs(q["bound"] - TYRE_BOUND) < 1e-6]
        if family in best:
            carried.append((family, best[family], "best within the bounds"))
        elif third:                               # a policy whose 1/3 point missed the bound: still carried over
            carried.append((family, third[0], "the 1/3 point (outside the bounds on validation)"))
    measured = {r["family"]: r for r in best_rows if r["status"] == "measured"}
    lqr_families = [f for f in best if pareto.PARETO_FAMILIES[f].kind == "preview_lqr"]
    if lqr_families:        # the best preview LQR on the held-out nominal roads, within the limits there if any is
        f = min(lqr_families, key=lambda f: (not measured[f]["within_limits"], measured[f]["comfort"]))
        carried.append((f, best[f], "best within the bounds"))
    carry_rows = []
    for family, p, why in carried:
        for road_class, speed in (NOMINAL, *CARRY_OVER):
            variants = [("as trained", p["controller"])]
            if previewing(family) and speed != NOMINAL[1]:
                variants.append(("redesigned", redesigned(family, p["vehicle"], p["controller"], speed, dt)))
            for how, ctrl in variants:
                row = dict(family=family, bound=p["bound"], road_class=road_class, speed=speed, design=how,
                           point=why)
                if ctrl is None:
                    row["status"] = "cannot be redesigned (its input count changes with the speed)"
                else:
                    row.update(status="measured", **ev.ratios(p["vehicle"], ctrl, road_class, speed))
                carry_rows.append(row)
    pair_rows = []
    for plain, learned in SAME_INFORMATION:
        for b in bounds:
            for family in (plain, learned):
                p = next((q for q in points.get(family, ()) if abs(q["bound"] - float(b)) < 1e-12), None)
                row = dict(family=family, bound=float(b), versus=learned if family == plain else plain)
                if p is None:
                    row["status"] = "not yet run"
                else:
                    row.update(status="measured", val_comfort_iso=p["row"]["comfort_ratio"],
                               **ev.ratios(p["vehicle"], p["controller"], *NOMINAL))
                pair_rows.append(row)
    missing = [f for f in ("policy", "policy_5m") if f not in {c[0] for c in carried}] + ([] if lqr_families else ["preview_lqr_*"])
    return best_rows, carry_rows, pair_rows, markdown(best_rows, carry_rows, pair_rows, missing, n_roads, duration,
                                                      seed)


def _f(v, fmt=".3f"):
    return "" if v is None else format(v, fmt) if isinstance(v, float) else str(v)


def markdown(best_rows, carry_rows, pair_rows, missing, n_roads, duration, seed) -> str:
    """The tables as markdown: best points per family, the carry-over, the same information at every bound."""
    lines = [f"Held-out roads: {n_roads} realisations of {duration:g} s (seed {seed}); ratios to the passive car "
             f"on the same roads. Article (PSMC): {' / '.join(f'{a:.2f}' for a in ARTICLE)}.", "",
             "**The best point of each family at tyre load <= 1/3**, class C at 20 m/s:", "",
             "| family | bound | heave / pitch / roll (unweighted) | mean | ISO-weighted mean | tyre load | "
             "peak travel [mm] | peak force [N] | force rate RMS [kN/s] | within limits | wall time [s] |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: |"]
    for r in best_rows:
        if r["status"] != "measured":
            lines.append(f"| {r['family']} | | {r['status']} | | | | | | | | |")
            continue
        lines.append(f"| {r['family']} | {r['bound']:.3g} | {r['heave_ratio']:.3f} / {r['pitch_ratio']:.3f} / "
                     f"{r['roll_ratio']:.3f} | {r['comfort']:.3f} | {r['comfort_iso']:.3f} | "
                     f"{r['tyre_load_ratio']:.3f} | {1e3 * r['travel_peak']:.1f} | {r['force_peak']:.0f} | "
                     f"{r['force_rate_rms'] / 1e3:.1f} | {'yes' if r['within_limits'] else 'no'} | "
                     f"{_f(r['wall_s'], '.0f')} |")
    lines += ["", "**Carry-over** to roads and speeds the points were not trained on:", "",
              "| family (bound) | road | speed [m/s] | design | heave / pitch / roll (unweighted) | mean | "
                  "ISO-weighted mean | tyre load (passive) | within limits |",
              "| --- | --- | ---: | --- | ---: | ---: | ---: | ---: | --- |"]
    for r in carry_rows:
        head = f"| {r['family']} ({r['bound']:.3g}) | {r['road_class']} | {r['speed']:g} | {r['design']} |"
        if r["status"] != "measured":
            lines.append(f"{head} {r['status']} | | | | |")
            continue
        lines.append(f"{head} {r['heave_ratio']:.3f} / {r['pitch_ratio']:.3f} / {r['roll_ratio']:.3f} | "
                     f"{r['comfort']:.3f} | {r['comfort_iso']:.3f} | {r['tyre_load_ratio']:.3f} "
                     f"({r['passive_tyre_load_ratio']:.3f}) | {'yes' if r['within_limits'] else 'no'} |")
    for f in missing:
        lines.append(f"| {f} | | | | not yet run | | | | |")
    lines += ["", "**The policy beside the LQR with the same information** at every bound, class C at 20 m/s:", "",
              "| family | bound | heave / pitch / roll (unweighted) | mean | ISO-weighted mean | tyre load | "
              "within limits |", "| --- | ---: | ---: | ---: | ---: | ---: | --- |"]
    for r in pair_rows:
        if r["status"] != "measured":
            lines.append(f"| {r['family']} | {r['bound']:.3g} | not yet run | | | | |")
            continue
        lines.append(f"| {r['family']} | {r['bound']:.3g} | {r['heave_ratio']:.3f} / {r['pitch_ratio']:.3f} / "
                     f"{r['roll_ratio']:.3f} | {r['comfort']:.3f} | {r['comfort_iso']:.3f} | "
                     f"{r['tyre_load_ratio']:.3f} | {'yes' if r['within_limits'] else 'no'} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("front", help="the output folder of jaxsusp tune RECIPE --pareto")
    ap.add_argument("--recipe", default=os.path.join(HERE, "pareto_preview.toml"), help="the front's recipe")
    ap.add_argument("--bounds", type=float, nargs="+", default=(0.25, 0.3333333, 0.45),
                    help="the front's tyre-load bounds to look for")
    ap.add_argument("--roads", type=int, default=64, help="held-out roads per condition")
    ap.add_argument("--duration", type=float, default=10.0, help="length of each held-out road [s]")
    ap.add_argument("--warmup", type=float, default=2.0, help="start of each road left out of the metrics [s]")
    ap.add_argument("--seed", type=int, default=1001, help="PRNG seed of the held-out roads")
    ap.add_argument("--log", nargs="+", default=None, help="the front command's progress output (wall times)")
    ap.add_argument("--out", default=None, help="folder for best_points.csv, carry_over.csv, preview_findings.md")
    args = ap.parse_args(argv)
    best_rows, carry_rows, pair_rows, text = findings(args.front, args.recipe, args.bounds, args.roads, args.duration,
                                           args.warmup, args.seed, args.log,
                                           os.path.join(args.out, "evaluations.json") if args.out else None)
    if args.out:
        io.write_csv_atomic(os.path.join(args.out, "best_points.csv"), best_rows)
        io.write_csv_atomic(os.path.join(args.out, "carry_over.csv"), carry_rows)
        io.write_csv_atomic(os.path.join(args.out, "same_information.csv"), pair_rows)
        io.write_text_atomic(os.path.join(args.out, "preview_findings.md"), text)
    print(text, end="")
    return best_rows, carry_rows, pair_rows


if __name__ == "__main__":
    main()
