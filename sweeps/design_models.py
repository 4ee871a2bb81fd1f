"""Which linear car should LQR and PSMC be designed on? ``linear()`` (c1 only, the note's choice) against
``equivalent_linear(v_rms)`` (statistical linearisation of the damper at the controlled car's own suspension
velocity, found by fixed-point iteration: design, simulate, measure v_rms, redesign).

    python3 sweeps/design_models.py [--roads 32] [--duration 10] [--seed 7]

Prints a markdown table: RMS heave/pitch/roll acceleration as fractions of the passive car's on the same
roads (ISO 8608 class C, 20 m/s, float64), RMS dynamic tyre load ratio, peak suspension travel, RMS force,
time share with a wheel off the road, and the suspension velocity RMS the design was iterated to.
"""

import argparse

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
import jaxsusp as js  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--roads", type=int, default=32)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--iterations", type=int, default=3)
    args = ap.parse_args()
    car, dt, warmup = js.VehicleParams.paper(), 1e-3, 2.0
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.roads)
    q = jax.vmap(lambda k: js.road.iso8608(k, "C", speed=20.0, duration=args.duration, dt=dt))(keys)
    k0 = js.integrate.warmup_steps(warmup, dt)

    def run(ctrl):
        tr = js.simulate(car, ctrl, q, dt)
        m = {k: float(np.mean(v)) for k, v in js.metrics.summary(tr, car, warmup=warmup).items()}
        m["v_rms"] = float(np.sqrt(np.mean(np.asarray(tr.suspension_velocity)[:, k0:] ** 2)))
        return m

    base = run(js.controllers.passive())
    rows = [("passive", "-", base)]
    makers = {"lqr": lambda model: js.controllers.lqr(model, speed=20.0, u_max=3000.0),
              "psmc": lambda model: js.controllers.psmc(car, u_max=3000.0, model=model)}
    for family, make in makers.items():
        rows.append((family, "linear()", run(make(car.linear()))))
        v = base["v_rms"]
        for _ in range(args.iterations):
            m = run(make(car.equivalent_linear(v)))
            rows.append((family, f"equivalent_linear({v:.3f})", m))
            v = m["v_rms"]
    print(f"{args.roads} class C roads at 20 m/s, {args.duration:g} s (warm-up {warmup:g} s), seed {args.seed}\n")
    print("| controller | design model | heave | pitch | roll | tyre load ratio | travel peak mm | force RMS N "
          "| wheel off road % | v_rms m/s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for family, model, m in rows:
        r = [m[f"{a}_acc_rms"] / base[f"{a}_acc_rms"] for a in ("heave", "pitch", "roll")]
        print(f"| {family} | {model} | {r[0]:.3f} | {r[1]:.3f} | {r[2]:.3f} | {m['tyre_load_ratio']:.3f} | "
              f"{1e3 * m['susp_defl_peak']:.1f} | {m['force_rms']:.0f} | {100 * m['tyre_liftoff_fraction']:.2f} | "
              f"{m['v_rms']:.3f} |")


if __name__ == "__main__":
    main()
