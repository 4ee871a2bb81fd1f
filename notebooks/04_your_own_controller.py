# %% [markdown]
# # Your own controller, end to end
#
# A controller you write gets everything a built-in one gets. This notebook takes one written outside the package,
# `hybrid_hook.py` beside it (a skyhook-groundhook law with a pair of gains per corner), simulates it over random
# roads against the passive car and Skyhook, differentiates a loss with respect to its eight gains, tunes it with
# `jaxsusp tune` and sweeps it with `jaxsusp sweep`, both naming it by its import path `"hybrid_hook:hybrid"`.
# Everything is sized to run in about a minute; for a real study raise `steps`, `batch` and `validation` in
# `hybrid_hook_tune.toml` and `realisations` in `hybrid_hook_sweep.toml`, and run the same two commands.

# %%
# %matplotlib inline
import os
import subprocess
import sys
import tempfile

import jax
jax.config.update("jax_enable_x64", True)          # float64, as the jaxsusp command runs
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from IPython.display import Image, Markdown, display

import jaxsusp as js
from jaxsusp import sweep_plots, tune

RUNS = tempfile.mkdtemp(prefix="jaxsusp-nb04-")    # every output of this notebook
CORNERS = ["FL", "FR", "RL", "RR"]

def jaxsusp_command(*args):
    """Run the command `jaxsusp ARGS` from this folder, as a shell would (a new process); its standard output."""
    done = subprocess.run([sys.executable, "-m", "jaxsusp", *args], capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"jaxsusp {' '.join(args)} failed:\n{done.stderr}")
    return done.stdout

# %% [markdown]
# ## 1. The module
#
# Per corner i, `U_i = -c_sky_i dz_i + c_gnd_i dzu_i`, saturated at `u_max`: `dz_i` is the absolute vertical
# velocity of body corner i, `dzu_i` that of wheel i. The force pushes the body up and the wheel down, so the first
# term is a damper from the body to the sky (comfort), the second one from the wheel to the ground (it damps the
# wheel hop). The controller computes the corner velocities with its own model of the car (`model`), never the
# plant's.
#
# Subclassing `jaxsusp.controllers.Controller` makes it a frozen dataclass and a JAX pytree; `param(shape=(4,))`
# fields are traced leaves (batched, differentiated, tuned); `update(state, obs)` returns the four forces,
# batch-last. The factory `hybrid(car, **options)` is what recipes and sweeps call.

# %%
display(Markdown(f"```python\n{open('hybrid_hook.py', encoding='utf-8').read()}\n```"))

# %%
import hybrid_hook                                  # the notebook's folder is on sys.path

car = js.VehicleParams.paper()                      # the plant, and the controller's model
ctrl = hybrid_hook.hybrid(car, c_sky=2500.0, c_gnd=300.0, u_max=3000.0)
print("what a recipe can tune:", ", ".join(tune.tunable_names("hybrid_hook:hybrid", ctrl)))
ctrl

# %% [markdown]
# ## 2. Over 16 roads, against passive and Skyhook
#
# `simulate_metrics` runs the whole batch in one compiled program and accumulates the metrics inside the rollout.
# The roads are ISO 8608 class C at 20 m/s, the same for every controller (common random numbers). The built-in
# Skyhook is the add-on form with the same sky-hook damping and force limit, so the hybrid differs from it by its
# groundhook term only. A user's controller runs on the XLA engine, the built-in ones on the native CPU kernel.

# %%
DT, WARMUP = 1e-3, 1.0
keys = jax.random.split(jax.random.PRNGKey(0), 16)
q = jax.vmap(lambda k: js.road.iso8608(k, "C", speed=20.0, duration=5.0, dt=DT))(keys)    # (roads, T, 4)
CONTROLLERS = {"passive": js.controllers.passive(),
               "skyhook": js.controllers.make("skyhook", car, c_sky=2500.0, u_max=3000.0),
               "hybrid-hook": ctrl}
METRICS = ["heave_acc_wk_rms", "pitch_acc_we_rms", "roll_acc_we_rms", "tyre_load_ratio", "susp_defl_peak",
           "force_rms"]

def per_road(controller):
    """One row per road: the metrics of ``controller`` on the roads ``q``."""
    return js.simulate_metrics(car, controller, q, dt=DT, warmup=WARMUP).to_dataframe()

frames = {label: per_road(c) for label, c in CONTROLLERS.items()}
print("engines:", {label: f.attrs["engine"] for label, f in frames.items()})
roads = pd.concat(frames, names=["controller"])
units = frames["passive"].attrs["units"]
comparison = roads.groupby("controller", sort=False)[METRICS].mean().T
comparison.index = [f"{m} [{units[m]}]" for m in METRICS]
comparison.round(4)

# %% [markdown]
# The groundhook term pushes on the body to hold the wheel, so it trades comfort against road holding; the loss
# decides how much of it is worth having.
#
# ## 3. Gradients with respect to the per-corner gains
#
# The rollout is a JAX program, so a loss of its metrics is differentiable with respect to every leaf of the
# controller. Here the weighted heave acceleration plus the tyre load ratio, each over the passive car's, on the
# same roads; one reverse-mode pass gives all eight derivatives, and a central difference checks one.

# %%
ref = frames["passive"][["heave_acc_wk_rms", "tyre_load_ratio"]].mean()

def loss(gains):
    """Comfort + road holding, each relative to the passive car (2 for the passive car)."""
    m = js.simulate_metrics(car, ctrl.replace(**gains), q, dt=DT, warmup=WARMUP)
    return (jnp.mean(m["heave_acc_wk_rms"]) / ref["heave_acc_wk_rms"]
            + jnp.mean(m["tyre_load_ratio"]) / ref["tyre_load_ratio"])

gains = dict(c_sky=ctrl.c_sky, c_gnd=ctrl.c_gnd)
value, grad = jax.value_and_grad(loss)(gains)
h = 0.1                                             # N s/m: a small step (float64)
e = jnp.zeros(4).at[0].set(h)
fd = (loss(dict(gains, c_gnd=gains["c_gnd"] + e)) - loss(dict(gains, c_gnd=gains["c_gnd"] - e))) / (2 * h)
print(f"loss {float(value):.5f}; d loss / d c_gnd[FL]: gradient {float(grad['c_gnd'][0]):.6e}, "
      f"central difference {float(fd):.6e}")
pd.DataFrame({f"d loss / d {k} [per kN s/m]": 1e3 * np.asarray(v) for k, v in grad.items()}, index=CORNERS)

# %% [markdown]
# A positive derivative says that more of that gain raises this loss. The front and rear corners differ: the axles
# carry different shares of the body, and pitch couples them.
#
# ## 4. Tuning it: `jaxsusp tune`
#
# The recipe names the factory by its import path; its `[controller]` table is the factory's options and
# `parameters` names the leaves to tune. The loss is that of `docs/tuning.md`: the three weighted comfort terms over
# the passive car's, plus penalties for the tyre load beyond 1/3 of the static load and the travel beyond 80 mm.
# The command runs as from a shell (`!jaxsusp ...` in a cell is the same); it prints its before/after table.

# %%
print(open("hybrid_hook_tune.toml", encoding="utf-8").read())
tune_out = os.path.join(RUNS, "hybrid_hook_tune")
display(Markdown(jaxsusp_command("tune", "hybrid_hook_tune.toml", "--out", tune_out, "--quiet")))

# %% [markdown]
# `js.load_tune` reads the run back; the parameter names `c_sky[0]` .. `c_gnd[3]` split into gain and corner:

# %%
t = js.load_tune(tune_out)
p = t.parameters.reset_index()
p[["gain", "corner"]] = p["parameter"].str.extract(r"(\w+)\[(\d)\]")
p["corner"] = p["corner"].astype(int).map(dict(enumerate(CORNERS)))
display(p.pivot(index="corner", columns="gain", values=["before", "after"]).round(1))
Image(filename=os.path.join(tune_out, "loss_curves.png"), width=650)

# %% [markdown]
# `tune.load_tuned` rebuilds the tuned controller from the run's `tuned_parameters.json` (the import path, the
# factory's options and the recipe's folder are recorded there). On the 16 roads of section 2, not those it was
# tuned on:

# %%
vehicle, tuned = tune.load_tuned(tune_out)
frames["hybrid-hook, tuned"] = js.simulate_metrics(vehicle, tuned, q, dt=DT, warmup=WARMUP).to_dataframe()
roads = pd.concat(frames, names=["controller"])
comparison = roads.groupby("controller", sort=False)[METRICS].mean().T
comparison.index = [f"{m} [{units[m]}]" for m in METRICS]
comparison.round(4)

# %% [markdown]
# Where the tyre load stays below its bound, that penalty is inactive and the loss asks for comfort alone. With
# `tyre_bound = 0.25` in the recipe's `[loss]` table road holding binds from the start, and the per-corner gains
# are free to answer differently front and rear, which one pair of gains for the whole car could not.
#
# ## 5. In a sweep: `jaxsusp sweep`
#
# A sweep's `[[controller]]` table names the factory the same way; a list is a grid axis (here two groundhook
# gains, each one number for all four corners). The module's source is part of the sweep's identity: edit it, and
# the sweep is another one.

# %%
print(open("hybrid_hook_sweep.toml", encoding="utf-8").read())
sweep_out = os.path.join(RUNS, "hybrid_hook_sweep")
jaxsusp_command("sweep", "hybrid_hook_sweep.toml", "--out", sweep_out, "--quiet")
s = js.load_sweep(sweep_out)
s

# %%
rows = sweep_plots.load_summary(sweep_out)
fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), layout="constrained")
sweep_plots.metric_vs_speed(rows, "heave_acc_wk_rms", title="ride comfort", ax=axes[0])
sweep_plots.metric_vs_speed(rows, "tyre_load_ratio", title="road holding", ax=axes[1])
pd.concat({m: s.summary.pivot_table(index="speed", columns="config", values=f"{m}_mean")
           for m in ("heave_acc_wk_rms", "tyre_load_ratio")}, axis=1).round(3)

# %% [markdown]
# ## From here
#
# * A sweep can name a finished tuning run with `kind = "tuned"` and `run = "DIR"`.
# * Give the controller state (`init(obs)` and a state returned by `update`), a design step (`prepare()`) or range
#   checks (`validate()`): the contract is on the docs page *Your own controller*.
# * `jaxsusp plot DIR` draws a sweep's standard figures.
