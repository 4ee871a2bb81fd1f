# %% [markdown]
# # Monte Carlo sweeps: controllers x roads x speeds
#
# One random-road run says little: the RMS body acceleration of a short ISO 8608 record scatters from road to road.
# `jaxsusp.sweep` runs a grid (controller configurations x road classes x speeds x layouts x vehicle variants),
# every grid point over the same road realisations, and writes one row per realisation (`results.csv`) and one per
# grid point (`summary.csv`, mean and 95 % interval). This notebook runs `sweeps/smoke.toml` (8 roads of 4 s per
# point); the same from a shell is `jaxsusp sweep sweeps/smoke.toml --out DIR`, and
# `jaxsusp sweep sweeps/article_grid.toml --out DIR` is a full-size grid.

# %%
# %matplotlib inline
import math
import os
import tempfile

import jax
jax.config.update("jax_enable_x64", True)          # the sweep file asks for float64
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import jaxsusp as js
from jaxsusp import sweep, sweep_plots

SWEEP = os.path.join("..", "sweeps", "smoke.toml")
print(open(SWEEP, encoding="utf-8").read())

# %% [markdown]
# A list in the file is a grid axis: two sky-hook dampings make two Skyhook configurations, so the grid is
# 3 configurations x 2 classes x 2 speeds = 12 points.

# %%
out = tempfile.mkdtemp(prefix="jaxsusp-sweep-")
sweep.run_sweep(SWEEP, out, progress=False)
tables = js.load_sweep(out)
tables

# %% [markdown]
# ## The tables
#
# `load_sweep` gives three DataFrames: `results` (one row per grid point and realisation), `summary` and
# `diverged` (empty here). The `config` column names each controller configuration uniquely; the units are in
# `attrs["units"]`.

# %%
res, summ = tables.results, tables.summary
units = res.attrs["units"]
print({c: units[c] for c in ("speed", "gd_n0", "ctrl_c_sky", "heave_acc_rms", "tyre_load_ratio")})
print("diverged realisations:", len(tables.diverged))
res[["config", "road_class", "speed", "realisation", "heave_acc_rms", "tyre_load_ratio", "diverged"]].head()

# %% [markdown]
# Pivot on `config`, never on `controller`: `controller` is the same for both Skyhook dampings, and a pivot on it
# would average them.

# %%
summ.pivot_table(index=["road_class", "speed"], columns="config", values="heave_acc_rms_mean").round(3)

# %% [markdown]
# ## Distribution over the road realisations
#
# Each box is one grid point's 8 roads. The spread is the road-to-road variability of a finite record; it shrinks
# as 1/sqrt(duration).

# %%
fig, axes = plt.subplots(1, 4, figsize=(13, 3.8), sharey=True, layout="constrained")
for ax, ((c, s), g) in zip(axes, res.groupby(["road_class", "speed"])):
    g.pivot(index="realisation", columns="config", values="heave_acc_rms").plot.box(ax=ax, rot=25)
    ax.set_title(f"class {c}, {s:g} m/s")
axes[0].set_ylabel(f"heave_acc_rms [{units['heave_acc_rms']}]")
res.groupby("config")["heave_acc_rms"].describe().round(3)

# %% [markdown]
# ## Means with 95 % intervals, against speed
#
# `summary.csv`'s interval is mean +- 1.96 s/sqrt(n). With n = 8 the Student-t quantile (2.36) would be wider:
# treat it as a guide and use more realisations for a published number.
#
# On an ISO 8608 road the road velocity is white noise with intensity proportional to Gd(n0) v, so for a linear car
# every RMS response grows as sqrt(v) and, from class to class, as sqrt(4) = 2. The table compares the passive
# car's ratios with these laws; its cubic spring and asymmetric damper are nonlinear, so it need not follow them
# exactly.

# %%
rows = sweep_plots.load_summary(out)
fig, axes = plt.subplots(2, 2, figsize=(11, 8), layout="constrained")
sweep_plots.metric_vs_speed(rows, "heave_acc_rms", title="comfort", ax=axes[0])
sweep_plots.metric_vs_speed(rows, "tyre_load_ratio", title="road holding", ax=axes[1])
passive = summ[summ["config"] == "passive"].pivot_table(index="road_class", columns="speed",
                                                         values="heave_acc_rms_mean")
print(f"sqrt(25 / 15) = {math.sqrt(25 / 15):.3f}, sqrt(Gd(C) / Gd(B)) = 2")
pd.concat({"25 m/s over 15 m/s, per class": passive[25.0] / passive[15.0],
           "class C over class B, per speed": passive.loc["C"] / passive.loc["B"]}).round(3)

# %% [markdown]
# ## Improvement over the passive car
#
# The ratio of each configuration's mean to the passive car's on the same class and speed; below 1 is better.

# %%
sweep_plots.improvement_heatmap(rows, "heave_acc_rms")

# %%
wide = summ.pivot_table(index=["road_class", "speed"], columns="config", values="heave_acc_rms_mean")
wide.div(wide["passive"], axis=0).drop(columns="passive").round(3)

# %% [markdown]
# ## Comfort against road holding
#
# Every realisation as one point. Ideal Skyhook replaces the passive damper's linear term c1 v by a damper to an
# inertial reference: the body modes (1-2 Hz) are damped better, but the wheel-hop mode (about 10 Hz) loses the
# damping c1 gave it, so the dynamic tyre load rises. The dashed line is the usual criterion, 1/3 of the static load.

# %%
colors = {config: f"C{i}" for i, config in enumerate(res["config"].unique())}
fig, ax = plt.subplots(figsize=(8, 5))
for (config, c), g in res.groupby(["config", "road_class"]):
    ax.scatter(g["tyre_load_ratio"], g["heave_acc_rms"], s=18, marker="o" if c == "B" else "^",
               color=colors[config], alpha=0.7, label=f"{config}, class {c}")
ax.axvline(1 / 3, color="0.4", ls="--", lw=1)
ax.set_xlabel("tyre_load_ratio [-] (RMS dynamic / static, worst corner)")
ax.set_ylabel(f"heave_acc_rms [{units['heave_acc_rms']}]")
ax.legend(fontsize="x-small", ncol=2)
ax.grid(True, alpha=0.3)

# %% [markdown]
# ## Common random numbers: compare paired
#
# Realisation r of every grid point drives over the same road, so a rough road is rough for every configuration.
# The paired difference d_r = x_b,r - x_a,r then has the variance var(x_a) + var(x_b) - 2 cov(x_a, x_b), below the
# var(x_a) + var(x_b) of a comparison on independent roads. Below: the 95 % half-width of the mean difference both
# ways, per class and speed, and how many unpaired realisations per configuration would give the paired width.

# %%
def paired_vs_unpaired(metric, a, b):
    """Mean of b - a per class and speed, and its 95 % half-widths, paired and unpaired."""
    w = res.pivot_table(index=["road_class", "speed", "realisation"], columns="config", values=metric)
    g = w.groupby(level=["road_class", "speed"])
    n = g.size()
    d = w[b] - w[a]
    dg = d.groupby(level=["road_class", "speed"])
    paired = 1.96 * dg.std() / np.sqrt(n)
    unpaired = 1.96 * np.sqrt((g[a].var() + g[b].var()) / n)
    return pd.DataFrame({"n": n, "mean_diff": dg.mean(), "paired": paired, "unpaired": unpaired,
                         "corr": g.apply(lambda x: x[a].corr(x[b])), "unpaired / paired": unpaired / paired,
                         "unpaired n for the paired width": n * (unpaired / paired) ** 2})

SKY = sorted(c for c in res["config"].unique() if c.startswith("skyhook"))
paired_vs_unpaired("heave_acc_rms", "passive", SKY[0]).round(3)

# %% [markdown]
# How much pairing buys depends on how alike the two responses are. The passive car's heave acceleration is
# dominated by the body resonance, Skyhook's by what the wheel-hop band still transmits, so their road-to-road
# fluctuations are only partly correlated. Two tunings of one controller respond to the same road features, so
# pairing helps more there; tuning compares near-identical designs, whose differences independent roads would
# drown. The median ratio of widths over the grid points, per metric:

# %%
pd.DataFrame({f"{b} vs {a}": {m: paired_vs_unpaired(m, a, b)["unpaired / paired"].median()
                              for m in ("heave_acc_rms", "heave_acc_wk_rms", "pitch_acc_rms", "roll_acc_rms",
                                        "tyre_load_ratio")}
              for a, b in (("passive", SKY[0]), (SKY[0], SKY[1]))}).round(2)

# %% [markdown]
# ## Resuming
#
# Every finished chunk is a file in `chunks/`: running the same sweep again skips them (an interrupted sweep resumes
# there), and the tables are the same. `jaxsusp plot DIR` (`sweep_plots.plot_sweep`) writes the standard figures.

# %%
sweep.run_sweep(SWEEP, out, progress=False)
again = js.load_sweep(out)
print("the same summary after a rerun:", again.summary.equals(summ))
[os.path.relpath(p, out) for p in sweep_plots.plot_sweep(out)]
