# %% [markdown]
# # Gradient tuning through whole rollouts
#
# Every rollout is a JAX program, so the RMS body acceleration over a random road is a differentiable function of
# every number in the car and the controller. `jaxsusp.tune` tunes a controller like a neural network: a loss from
# the comfort and road-holding metrics, a fresh batch of ISO 8608 roads every step (stochastic gradients of the
# expected loss), Adam, and held-out roads to check that the gains generalise. Here the article's PSMC is tuned on
# 8 roads of 4 s per step for 15 steps, about a minute; the full-size run (64 roads of 10 s, 80 steps) is
# `jaxsusp tune tuning/psmc_article_road.toml --out DIR`.

# %%
# %matplotlib inline
import dataclasses
import os
import tempfile

import jax
jax.config.update("jax_enable_x64", True)          # float64, as the jaxsusp command runs
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import jaxsusp as js
from jaxsusp import plots, tune

# %% [markdown]
# ## The recipe
#
# What `jaxsusp tune` reads. The tuned PSMC parameters are the sliding-surface gains `k1` [1/s] (how fast the body follows its reference), the force weights
# `R` (large: softer control), the boundary-layer widths `eps` of the robust term (wide: smooth, narrow: chatter),
# the reference low-pass `ref_hz` [Hz] and a wheel damping `groundhook` [N s/m].

# %%
RECIPE = """
[tune]
name = "psmc_notebook"
family = "psmc"
parameters = ["k1", "R", "eps", "ref_hz", "groundhook"]
steps = 15
learning_rate = 0.15
mode = "auto"
eval_every = 3
seed = 0

[controller]
u_max = 3000.0
groundhook = 200.0

[roads]
road_class = "C"
speeds = [20.0]
duration = 4.0
warmup = 1.0
batch = 8
validation = 16

[loss]
travel_limit = 0.08
tyre_bound = 0.3333333
force_limit = 3000.0
"""
folder = tempfile.mkdtemp(prefix="jaxsusp-tune-")
recipe = os.path.join(folder, "psmc_notebook.toml")
with open(recipe, "w", encoding="utf-8") as f:
    f.write(RECIPE)

# %% [markdown]
# ## The loss
#
# Dimensionless, averaged over the roads: three comfort terms, the ISO 2631 weighted RMS accelerations (Wk heave,
# We pitch and roll) each over the passive car's on the same roads (1 each for the passive car), plus penalties
# that are zero inside the limits and grow quadratically beyond: suspension travel beyond 80 mm, the RMS dynamic
# tyre load beyond 1/3 of the static load (the usual road-holding criterion), the force beyond 3 kN. An excess of
# 10 % of a limit costs as much as one comfort term.
#
# The optimiser never sees the physical parameters: each positive one is `p = p0 softplus(r + c)` with
# `softplus(c) = 1`, so every raw variable `r` starts at 0, a step is a relative change whatever the unit, and no
# step can make a gain negative.

# %% [markdown]
# ## Tuning
#
# `tune.run_recipe` is what `jaxsusp tune RECIPE --out DIR` runs; `js.load_tune(DIR)` reads the run back as
# DataFrames: the loss history, the tuned parameters and the validation metrics, before and after.

# %%
out = os.path.join(folder, "run")
res = tune.run_recipe(recipe, out, progress=False)
t = js.load_tune(out)
t

# %%
t.parameters

# %%
rows = ["loss", "heave_acc_wk_rms", "pitch_acc_we_rms", "roll_acc_we_rms", "tyre_load_ratio", "susp_defl_peak",
        "force_rms"]
t.validation.loc[rows]

# %% [markdown]
# ## Where the loss comes from
#
# The validation loss split into its terms (one weight on at a time). `tune.Tuner` holds the compiled loss and the
# held-out roads, reusing the run's programs.

# %%
problem, _ = tune.problem_from_recipe(tune.load_recipe(recipe))
tuner = tune.Tuner(problem)
TERMS = ("heave", "pitch", "roll", "travel", "tyre", "force")

def loss_terms(raw):
    """The validation loss of the raw variables, term by term."""
    _, m = tuner.value(raw, tuner.val_stream, tuner.val_scale)
    w = problem.weights
    one = lambda k: dataclasses.replace(w, **{x: getattr(w, x) if x == k else 0.0 for x in TERMS})  # noqa: E731
    return {k: float(tune.loss_from_metrics(dataclasses.replace(problem, weights=one(k)), m, tuner.val_scale))
            for k in TERMS}

terms = pd.DataFrame({"start": loss_terms(tune.initial_raw(problem)), "tuned": loss_terms(res["raw"])})
terms.loc["sum"] = terms.sum()
terms.round(4)

# %% [markdown]
# The PSMC buys its comfort by cancelling the suspension forces, which also takes the damping away from the
# wheel-hop mode (about 10 Hz): the wheels bounce and the dynamic tyre load grows. Read the start column to see
# which term dominates, and the tuned one to see what the optimiser traded for it.
#
# ## Is the gradient worth it?
#
# `tune.random_search` draws as many candidates around the start as the run took steps, each on the same fresh
# training batch as that step, and keeps the one with the lowest training loss. Its running best is optimistic
# (a candidate that met a smooth batch wins); its validation loss is the honest number.

# %%
rs = tune.random_search(problem, len(t.history), spread=1.0, seed=1)
h = t.history
fig, (ax_loss, ax_par) = plt.subplots(1, 2, figsize=(13, 4.5), layout="constrained")
plots.loss_curves(h["step"], h["train_loss"], [(0, t.validation.loc["loss", "before"])]
                  + list(h.dropna(subset=["val_loss"])[["step", "val_loss"]].itertuples(index=False)),
                  others={"random search: best training loss": ([r["step"] for r in rs["history"]],
                                                                [r["train"] for r in rs["history"]])},
                  title="training and validation loss", ax=ax_loss)
ax_loss.plot([len(h)], [rs["val"]], "s", color="tab:green", label="random search: validation of its best")
ax_loss.legend(fontsize="small")
t.parameters["ratio"].plot.barh(ax=ax_par, color="tab:blue")
ax_par.axvline(1.0, color="0.3", lw=1)
ax_par.set_xlabel("tuned / start")
ax_par.invert_yaxis()
pd.Series({"start": t.validation.loc["loss", "before"], "gradient descent": t.validation.loc["loss", "after"],
           "random search": rs["val"]}, name="validation loss").round(3)

# %% [markdown]
# The training curve is noisy because every step sees other roads; the validation curve, always on the same
# held-out roads, is the one to read.
#
# ## One validation road, before and after
#
# `js.simulate` records the whole time history (tuning only accumulates metrics inside the rollout). Validation
# road 0 is drawn from the first key of the validation split; as an array it is the same road as in the rollout.

# %%
car = problem.base_vehicle
key = jax.random.split(tune.validation_key(problem), problem.n_val)[0]
q = js.road.iso8608(key, problem.road_class, problem.speeds[0], problem.duration, problem.dt,
                    wheelbase=float(car.a + car.b))
runs = {"passive": (car, js.controllers.passive()), "PSMC, article": (car, problem.base_controller),
        "PSMC, tuned": (res["vehicle"], res["controller"])}
frames = {name: js.simulate(v, c, q, problem.dt).to_dataframe() for name, (v, c) in runs.items()}
_, m_val = tuner.value(res["raw"], tuner.val_stream, tuner.val_scale)
after = frames["PSMC, tuned"].loc[problem.warmup:, "heave_acc"]
print(f"tuned, road 0: RMS heave acceleration {np.sqrt(np.mean(after ** 2)):.5f} m/s^2 from the trajectory, "
      f"{float(m_val['heave_acc_rms'][0]):.5f} m/s^2 from the tuning rollout")

# %% [markdown]
# Left, the time histories after the warm-up: heave acceleration, the front-left dynamic tyre load over the static
# load, and the actuator force. Right, the heave PSD (Welch); the shaded bands are the body modes (0-5 Hz) and the
# wheel hop (10-20 Hz). The table integrates the PSD over both bands. Where the dynamic tyre load reaches -1 times
# the static load a real tyre would leave the road; the default linear tyre pulls instead
# (`VehicleParams.tyre_liftoff` makes it one-sided).

# %%
static_fl = float(car.static_wheel_load()[0])
series = {name: {"heave_acc": df["heave_acc"], "tyre load FL / static": float(car.kt) * df["tyre_defl_fl"] / static_fl,
                 "u_fl": df["u_fl"]} for name, df in frames.items()}
fig = plt.figure(figsize=(14, 6.5), layout="constrained")
axes = fig.subplot_mosaic([["heave", "psd"], ["tyre", "psd"], ["force", "psd"]], width_ratios=[1.6, 1])
time = frames["passive"].index.to_numpy()
plots.time_histories(time, series, list(series["passive"]), {"heave_acc": "m/s$^2$", "tyre load FL / static": "-",
                                                             "u_fl": "N"},
                     warmup=problem.warmup, window=1.5, ax=[axes["heave"], axes["tyre"], axes["force"]])
psd, bands = {}, {}
for name, df in frames.items():
    f, p = js.metrics.welch(df.loc[problem.warmup:, "heave_acc"].to_numpy(), fs=1 / problem.dt, nperseg=1024)
    psd[name] = np.asarray(p)
    bands[name] = {f"{lo:g}-{hi:g} Hz": float(js.metrics.band_rms(f, p, lo, hi)) for lo, hi in ((0, 5), (10, 20))}
f = np.asarray(f)
plots.psd_comparison(f, psd, ylabel="heave acc. PSD [(m/s$^2$)$^2$/Hz]", xlim=(0, 30), ax=axes["psd"])
shown = np.concatenate([p[(f > 0) & (f <= 30)] for p in psd.values()])       # the y range of the band shown
axes["psd"].set_ylim(0.5 * shown.min(), 2 * shown.max())
pd.DataFrame(bands).T.round(4).rename_axis("heave acc. band RMS [m/s^2]")

# %% [markdown]
# ## Forward or reverse mode?
#
# Reverse mode runs the rollout forward, then backwards through time; the scan is checkpointed (each chunk of
# `checkpoint_every` steps is recomputed), so it costs a few forward passes whatever the number of parameters. Forward mode carries one tangent per scalar parameter through a single forward pass: no
# stored trajectory, but about one pass per scalar. `mode = "auto"` times reverse mode and tries forward mode only
# where it can win; the run recorded its choice:

# %%
print("mode:", res["mode"], "| timed seconds per gradient:", res["timings"])
print(res["mode_note"])

# %% [markdown]
# ## From here
#
# * `jaxsusp tune RECIPE --out DIR` runs the same (and resumes); `tune.load_tuned(DIR)` rebuilds the tuned
#   `(vehicle, controller)`, and a sweep can name the run (`kind = "tuned"`).
# * Robust tuning over several plants (a `[variants]` table, e.g. actuator lags): `tuning/psmc_robust_lag.toml`.
# * `jaxsusp tune RECIPE --pareto --out DIR` tunes every controller family at several tyre-load bounds and draws
#   the comfort / road-holding fronts, controllers compared at equal road holding.
# * More roads per step lower the gradient noise (as 1/sqrt(batch)).
