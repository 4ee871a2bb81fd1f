"""Does PSMC's fuzzy compensation buy anything on plants its model does not describe?

Evaluates PSMC on the plants of ``tuning/psmc_fuzzy_mismatch.toml`` (body mass -20 % and +20 %, each with
ideal actuators and with a 10 ms lag; every plant with the c2, c3 and kn the controller's linear model
omits) on held-out roads (``--roads`` per plant of ``--duration`` s from ``--seed``, class C at 20 m/s):
the article's law as the recipes start it, and the tuned controller of each run given, each once as it is
and once with the fuzzy adaptation switched off (``rate`` = 0, so the fuzzy weights stay 0). Per
controller and plant: the unweighted and ISO 2631 weighted RMS heave / pitch / roll over that plant's
passive car (mean of the three), the RMS dynamic tyre load ratio, and whether the travel, force and
force-rate limits and the 1/3 tyre-load bound hold; then per controller the means over the plants.

    python3 tuning/fuzzy_premise.py runs/psmc_fuzzy_mismatch runs/psmc_fuzzy_mismatch_fuzzy
        [--recipe tuning/psmc_fuzzy_mismatch.toml] [--roads 32] [--duration 10] [--seed 1001] [--out DIR]

With ``--out``, writes ``fuzzy_premise.csv`` and ``fuzzy_premise.md`` there (atomically); the markdown
is printed either way.
"""

import argparse
import itertools
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
if os.path.isdir(os.path.join(HERE, os.pardir, "jaxsusp")):      # this checkout's jaxsusp, not an installed one
    sys.path.insert(0, os.path.dirname(HERE))
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import jaxsusp as js  # noqa: E402
from jaxsusp import io, tune  # noqa: E402
from jaxsusp.controllers import make  # noqa: E402

_AXES = (("heave_acc_rms", "heave_acc_wk_rms"), ("pitch_acc_rms", "pitch_acc_we_rms"),
         ("roll_acc_rms", "roll_acc_we_rms"))
TYRE_BOUND = 1.0 / 3.0


def plants(recipe: dict) -> list[dict]:
    """The recipe's ``[variants]`` combinations, the last field fastest."""
    v = recipe.get("variants") or {}
    return [dict(zip(v, values)) for values in itertools.product(*v.values())]


def evaluate(recipe: dict, controllers: list, n_roads: int, duration: float, warmup: float, seed: int) -> list[dict]:
    """One row per (controller, fuzzy on/off, plant): ratios to that plant's passive car and the limits."""
    r, loss = recipe["roads"], recipe["loss"]
    dt, car = float(r["dt"]), js.config.vehicle_from_table(recipe.get("vehicle", {}))
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 0x484F4C44), n_roads)
    stream = js.road.iso8608_stream(keys, r["road_class"], float(r["speeds"][0]), duration, dt,
                                    wheelbase=float(car.a + car.b))

    def metrics(plant, ctrl):
        m = js.simulate_metrics(plant, ctrl, stream, dt, warmup=warmup, bands=(), travel_limit=loss.travel_limit,
                                force_limit=loss.force_limit, allow_long=True)
        return {k: float(np.mean(np.asarray(v))) for k, v in m.items() if k != "engine"}

    rows = []
    cells = plants(recipe)
    refs = [metrics(car.replace(**cell), js.controllers.passive()) for cell in cells]
    rate_limit = loss.force_rate_limit if loss.force_rate else np.inf
    for name, ctrl in controllers:
        for fuzzy in ("on", "off"):
            c = ctrl if fuzzy == "on" else ctrl.replace(rate=0.0 * ctrl.rate)
            for cell, ref in zip(cells, refs):
                m = metrics(car.replace(**cell), c)
                row = dict(controller=name, fuzzy=fuzzy, rate=float(np.mean(np.asarray(c.rate))), **cell)
                row["comfort"] = float(np.mean([m[p] / ref[p] for p, _ in _AXES]))
                row["comfort_iso"] = float(np.mean([m[w] / ref[w] for _, w in _AXES]))
                for (p, _), axis in zip(_AXES, ("heave", "pitch", "roll")):
                    row[f"{axis}_ratio"] = m[p] / ref[p]
                row.update(tyre_load_ratio=m["tyre_load_ratio"], travel_peak=m["susp_defl_peak"],
                           force_peak=m["force_peak"], force_rate_rms=m["force_rate_rms"])
                row["within_limits"] = bool(m["tyre_load_ratio"] <= TYRE_BOUND
                                            and m["susp_defl_peak"] <= loss.travel_limit
                                            and m["force_peak"] <= loss.force_limit * (1 + 1e-9)
                                            and m["force_rate_rms"] <= rate_limit)
                rows.append(row)
    return rows


def markdown(rows: list, fields: list, n_roads: int, duration: float, seed: int) -> str:
    """Per controller and plant, then the means over the plants."""
    lines = [f"Held-out roads: {n_roads} per plant of {duration:g} s (seed {seed}); ratios to each plant's passive "
             f"car.", "", "**Per plant:**", "", "| controller | fuzzy | " + " | ".join(fields) + " | heave / pitch / roll (unweighted) | "
             "mean | ISO-weighted mean | tyre load | within limits |",
             "| --- | --- | " + " | ".join("---:" for _ in fields) + " | ---: | ---: | ---: | ---: | --- |"]
    for r in rows:
        lines.append(f"| {r['controller']} | {r['fuzzy']} (rate {r['rate']:.3g}) | "
                     + " | ".join(f"{r[f]:g}" for f in fields)
                     + f" | {r['heave_ratio']:.4f} / {r['pitch_ratio']:.4f} / {r['roll_ratio']:.4f} | "
                       f"{r['comfort']:.4f} | {r['comfort_iso']:.4f} | {r['tyre_load_ratio']:.4f} | "
                       f"{'yes' if r['within_limits'] else 'no'} |")
    lines += ["", "**Over the plants:**", "", "| controller | fuzzy | mean over plants: comfort (unweighted) | ISO-weighted | tyre load | "
                  "worst tyre load | plants within limits |", "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for (name, fuzzy), group in itertools.groupby(rows, key=lambda r: (r["controller"], r["fuzzy"])):
        g = list(group)
        lines.append(f"| {name} | {fuzzy} | {np.mean([r['comfort'] for r in g]):.4f} | "
                     f"{np.mean([r['comfort_iso'] for r in g]):.4f} | {np.mean([r['tyre_load_ratio'] for r in g]):.4f} | "
                     f"{max(r['tyre_load_ratio'] for r in g):.4f} | {sum(r['within_limits'] for r in g)} / {len(g)} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="*", help="output folders of jaxsusp tune runs of PSMC on these plants")
    ap.add_argument("--recipe", default=os.path.join(HERE, "psmc_fuzzy_mismatch.toml"),
                    help="the recipe whose plants, roads and limits are used (and whose start is the article's law)")
    ap.add_argument("--roads", type=int, default=32, help="held-out roads per plant")
    ap.add_argument("--duration", type=float, default=10.0, help="length of each held-out road [s]")
    ap.add_argument("--warmup", type=float, default=2.0, help="start of each road left out of the metrics [s]")
    ap.add_argument("--seed", type=int, default=1001, help="PRNG seed of the held-out roads")
    ap.add_argument("--out", default=None, help="folder for fuzzy_premise.csv and fuzzy_premise.md")
    args = ap.parse_args(argv)
    recipe = tune.load_recipe(args.recipe)
    car = js.config.vehicle_from_table(recipe.get("vehicle", {}))
    controllers = [("article's law (the recipes' start)", make("psmc", car, **recipe["controller"]))]
    for run in args.runs:
        controllers.append((os.path.basename(os.path.normpath(run)), tune.load_tuned(run)[1]))
    rows = evaluate(recipe, controllers, args.roads, args.duration, args.warmup, args.seed)
    text = markdown(rows, list(recipe.get("variants") or {}), args.roads, args.duration, args.seed)
    if args.out:
        io.write_csv_atomic(os.path.join(args.out, "fuzzy_premise.csv"), rows)
        io.write_text_atomic(os.path.join(args.out, "fuzzy_premise.md"), text)
    print(text, end="")
    return rows


if __name__ == "__main__":
    main()
