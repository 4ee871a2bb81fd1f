"""How does a tuned controller hold up on plants it was not tuned on?

Evaluates the tuned controller of each ``jaxsusp tune FILE --out DIR`` run on plant variants (any
VehicleParams leaf, ``--vary field=v1,v2,...``; several ``--vary`` make their product), every run on
the same held-out roads (the run's road settings, ``--roads`` realisations from ``--seed``), and prints
one markdown table: per run and variant the ISO 2631 weighted RMS of heave, pitch and roll over the
passive car of the same variant, the RMS dynamic tyre load ratio, the peak suspension travel and the loss.
The controller keeps the design it was tuned with (PSMC's prediction, LQR's gain): only the plant varies.

    python3 tuning/robustness.py runs/psmc_lag_aware runs/psmc_robust_lag \\
        --vary actuator_tau=0,0.005,0.01,0.02 [--roads 72] [--seed 1]
"""

import argparse
import json
import os

import jax

jax.config.update("jax_enable_x64", True)
from jaxsusp import io, tune  # noqa: E402


def _vary(text: str) -> tuple:
    field, _, values = text.partition("=")
    if not field or not values:
        raise argparse.ArgumentTypeError(f"--vary {text!r}; allowed: field=v1,v2,... (e.g. actuator_tau=0,0.01)")
    try:
        return field, tuple(float(v) for v in values.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--vary {text!r}: the values must be numbers") from None


def evaluate_run(out_dir: str, variants: tuple, n_roads: int, seed: int) -> list[dict]:
    """Per variant, the validation metrics of ``out_dir``'s tuned controller (see the module docstring)."""
    with open(os.path.join(out_dir, "tuned_parameters.json"), encoding="utf-8") as f:
        start = json.load(f)["start_configuration"]
    vehicle, controller = tune.load_tuned(out_dir)
    r = start["roads"]
    # the tuned pair as the start of a problem on the variants: its raw variables at 0 are the tuned values
    problem = tune.make_problem(start["family"], start["parameters"][:1], vehicle=vehicle, controller=controller,
                                weights=tune.LossWeights(**start["loss"]), road_class=r["road_class"],
                                speeds=tuple(float(s) for s in r["speeds"]), duration=float(r["duration"]),
                                dt=float(r["dt"]), warmup=float(r["warmup"]), batch=n_roads, n_val=n_roads,
                                checkpoint_every=r["checkpoint_every"], seed=seed, variants=variants)
    rows = tune.Tuner(problem).validation_by_variant(tune.initial_raw(problem))
    return [dict(run=os.path.basename(os.path.normpath(out_dir)), **row) for row in rows]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="output directories of jaxsusp tune runs")
    ap.add_argument("--vary", type=_vary, action="append", required=True, help="field=v1,v2,... (repeatable)")
    ap.add_argument("--roads", type=int, default=72, help="held-out roads, split evenly over the variants")
    ap.add_argument("--seed", type=int, default=1, help="PRNG seed of the roads (tuning validated on seed 0)")
    args = ap.parse_args(argv)
    variants = tuple(args.vary)
    rows = [row for run in args.runs for row in evaluate_run(run, variants, args.roads, args.seed)]
    fields = [k for k, _ in variants]
    columns = ["run", *fields, "heave_ratio", "pitch_ratio", "roll_ratio", "tyre_load_ratio", "susp_defl_peak", "loss"]
    print(io.markdown_table(rows, columns), end="")
    return rows


if __name__ == "__main__":
    main()
