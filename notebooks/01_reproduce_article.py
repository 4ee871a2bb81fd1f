# %% [markdown]
# # Reproducing the article's comparison
#
# *Nonlinear Predictive Sliding Mode Control for Active Suspension System* compares a passive car, Skyhook and a
# predictive sliding-mode controller (PSMC) on a 7-DOF nonlinear full car over random roads. This notebook runs
# `jaxsusp.reproduce` on 8 roads of 6 s so that it finishes in about a minute; `jaxsusp reproduce --out results`
# runs the full size (200 roads of 20 s).

# %%
# %matplotlib inline
import os
import tempfile

import jax
jax.config.update("jax_enable_x64", True)          # float64, as the jaxsusp command runs
import matplotlib.pyplot as plt
import pandas as pd
from IPython.display import Image, Markdown, display

import jaxsusp as js
from jaxsusp.reproduce import ReproduceConfig, reproduce

# %% [markdown]
# ## Run it
#
# One call rolls out five controllers on the same roads (common random numbers) and writes the table, the
# article's figures and a summary of its claims.

# %%
cfg = ReproduceConfig(n_roads=8, duration=6.0, n_psd=4, n_tradeoff=8, tradeoff_R=(1e-3, 0.1, 1.0, 10.0))
out = tempfile.mkdtemp(prefix="jaxsusp-reproduce-")
results = reproduce(out, cfg, progress=False)
sorted(os.listdir(out))

# %% [markdown]
# ## The table
#
# `results["table"]` has one row per metric and controller: a long table that pivots to any view. Body
# accelerations as a ratio to the passive car, next to the article's ratios:

# %%
table = pd.DataFrame(results["table"])
body = table[table["metric"].str.fullmatch(r"(heave|pitch|roll)_acc_(rms|peak)")
             & table["controller"].isin(["skyhook", "psmc"])]
(body.pivot_table(index="metric", columns="controller", values=["ratio_to_passive", "article_ratio"])
     .swaplevel(axis=1).sort_index(axis=1).round(2))

# %% [markdown]
# Comfort, travel and road holding in their units (mean over the roads):

# %%
rows = ["heave_acc_wk_rms", "susp_defl_peak", "tyre_load_ratio", "force_rms"]
table.pivot_table(index=["metric", "unit"], columns="controller", values="mean").loc[rows].round(3)

# %% [markdown]
# ## Road to road
#
# `per_realisation.csv` holds every road's metrics. The spread across roads is what a single run would not show.

# %%
per_road = pd.read_csv(os.path.join(out, "per_realisation.csv"))
fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), layout="constrained")
for ax, metric, unit in zip(axes, ["heave_acc_rms", "tyre_load_ratio"], ["m/s$^2$", "-"]):
    per_road.pivot(index="realisation", columns="controller", values=metric).plot.box(ax=ax, rot=20)
    ax.set_ylabel(f"{metric} [{unit}]")
axes[1].axhline(1 / 3, color="0.4", ls="--", lw=1)
per_road.groupby("controller")[["heave_acc_rms", "tyre_load_ratio"]].agg(["mean", "std"]).round(3)

# %% [markdown]
# ## Which of the article's claims hold
#
# Written by `reproduce` from the numbers above (`summary.md`).

# %%
display(Markdown(open(os.path.join(out, "summary.md"), encoding="utf-8").read()))

# %% [markdown]
# ## The article's figures
#
# Figure 2 (heave acceleration), 5 (suspension deflection) and 10 (heave PSD), as written to `out`; the other
# figures (pitch, roll, tyre deflection, actuator forces) are beside them.

# %%
for name in ("fig02_heave_acceleration.png", "fig05_suspension_deflection_left.png", "fig10_heave_psd.png"):
    display(Image(filename=os.path.join(out, name), width=800))

# %% [markdown]
# ## What the article does not show: comfort costs road holding
#
# Raising PSMC's force weight R moves it along one curve, from the article's comfort towards passive-like tyre
# loads. The dashed line is the usual road-holding criterion: RMS dynamic tyre load below a third of the static load.

# %%
display(Image(filename=os.path.join(out, "tradeoff_comfort_tyre_load.png"), width=650))
pd.DataFrame(results["tradeoff"]["curve"]).round(3)

# %% [markdown]
# ## One case by hand
#
# The same building blocks, one at a time: a car, a controller, a road, a rollout. Each prints as one line.

# %%
car = js.VehicleParams.paper()
car

# %%
ctrl = js.controllers.psmc(car, u_max=3000.0)
ctrl

# %%
keys = jax.random.split(jax.random.PRNGKey(1), 4)
q = jax.vmap(lambda k: js.road.iso8608(k, "C", speed=20.0, duration=6.0, dt=1e-3))(keys)    # (4 roads, T, 4)
traj = js.simulate(car, ctrl, q[0], dt=1e-3)
traj

# %% [markdown]
# `to_dataframe()` gives the time histories with named columns, indexed by time; the units are in `attrs`.

# %%
df = traj.to_dataframe()
units = df.attrs["units"]
cols = ["heave_acc", "susp_defl_fl", "tyre_defl_fl", "u_fl"]
axes = df.loc[2.0:5.0, cols].plot(subplots=True, figsize=(10, 6), legend=False, grid=True)
for ax, c in zip(axes, cols):
    ax.set_ylabel(f"{c} [{units[c]}]")
df.filter(like="_fl").loc[2.0:].head(3)

# %% [markdown]
# `simulate_metrics` accumulates the metrics inside the rollout, one row per road in `to_dataframe()`:

# %%
m = js.simulate_metrics(car, ctrl, q, dt=1e-3, warmup=2.0)
m

# %%
m.to_dataframe()[["heave_acc_rms", "pitch_acc_rms", "roll_acc_rms", "tyre_load_ratio", "force_rms"]].describe()
