# %% [markdown]
# # Beyond the article: preview and learned controllers
#
# How much comfort does seeing the road ahead buy, at the road holding the article never reports? Every family
# of `tuning/pareto_preview.toml` (the passive damper, Skyhook, LQR, PSMC, preview LQR with the wheelbase preview
# alone and with a sensor 2, 5 and 10 m ahead, a learned policy without preview and with the 5 m preview) is tuned
# at several tyre-load bounds on class C roads at 20 m/s, then re-evaluated on roads the tuning never drew:
#
# ```
# jaxsusp tune tuning/pareto_preview.toml --pareto --bounds 0.25 0.3333333 0.45 --out runs/pareto_preview
# python3 tuning/preview_findings.py runs/pareto_preview --out tuning/results/preview
# ```
#
# Training a front takes an hour or more, so this notebook reads the second command's tables, stored under
# `tuning/results/preview/`. A family without a finished point reads "not yet run".

# %%
# %matplotlib inline
import os

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

RESULTS = os.path.join(os.pardir, "tuning", "results", "preview")
best = pd.read_csv(os.path.join(RESULTS, "best_points.csv"))
carry = pd.read_csv(os.path.join(RESULTS, "carry_over.csv"))
pairs = pd.read_csv(os.path.join(RESULTS, "same_information.csv"))
ARTICLE = {"heave": 0.32, "pitch": 0.30, "roll": 0.34}

# %% [markdown]
# ## The best point of each family at tyre load <= 1/3
#
# For each family, the most comfortable finished point whose validation tyre load, peak travel and force rate
# are within the bounds, on 64 held-out roads of 10 s. *comfort* is the mean of the unweighted RMS heave, pitch
# and roll accelerations over the passive car's on the same roads (the article's measure), *comfort_iso* the same
# with the ISO 2631 weightings (what the tuning minimised). `within_limits` checks tyre load, travel, peak force
# and force rate again on the held-out roads; `wall_s` is the point's training time.

# %%
shown = ["family", "bound", "heave_ratio", "pitch_ratio", "roll_ratio", "comfort", "comfort_iso", "tyre_load_ratio",
         "within_limits", "wall_s", "status"]
best[[c for c in shown if c in best]].round(3)

# %%
measured = best[best["status"] == "measured"]
fig, ax = plt.subplots(figsize=(11, 4), layout="constrained")
x = np.arange(len(measured))
for i, axis in enumerate(("heave", "pitch", "roll")):
    ax.bar(x + (i - 1) * 0.27, measured[f"{axis}_ratio"], 0.27, label=axis)
    ax.axhline(ARTICLE[axis], color=f"C{i}", ls=":", lw=1)
ax.axhline(1.0, color="k", lw=0.8)
ax.set_xticks(x, measured["family"], rotation=30, ha="right")
ax.set_ylabel("RMS acceleration / passive (unweighted)")
ax.set_title("best point at tyre load <= 1/3, held-out class C roads at 20 m/s (dotted: the article's PSMC)")
ax.legend(loc="upper right")
plt.show()

# %% [markdown]
# ## Off the training roads
#
# The best policies and the best preview LQR on classes B and D at 20 m/s and on class C at 10 and 30 m/s. A
# previewing controller is designed for 20 m/s: its horizon is a number of control periods, which covers another
# distance at another speed (beyond the sensor the engine hands zeros). *as trained* runs it unchanged;
# *redesigned* designs it for the road's speed with the tuned weights (the policy: its taps placed for that speed,
# where their number does not change).

# %%
carry.pivot_table(index=["family", "design"], columns=["road_class", "speed"], values="comfort").round(3)

# %%
carry.pivot_table(index=["family", "design"], columns=["road_class", "speed"], values="tyre_load_ratio").round(3)

# %% [markdown]
# ## The policy against the LQR that sees the same road
#
# At every bound of the front: the policy without preview beside LQR, and the policy with the 5 m preview beside
# preview LQR with the 5 m preview, on the same held-out roads.

# %%
pairs.pivot_table(index="bound", columns="family", values="comfort").round(3)

# %% [markdown]
# ## The article's premise: does the fuzzy compensator buy anything?
#
# PSMC's fuzzy compensator is meant to learn what its linear model omits. On plants that differ from the model
# (mass -20 % and +20 %, ideal and 10 ms lagging actuators, every plant with the unmodelled c2, c3 and kn), PSMC is
# tuned twice: the sliding gains alone (`psmc_fuzzy_mismatch`) and also the adaptation rate lambda and the
# fuzzy memberships (`psmc_fuzzy_mismatch_fuzzy`). Each, and the article's law, is evaluated with its
# adaptation as tuned and switched off (rate 0):
#
# ```
# jaxsusp tune tuning/psmc_fuzzy_mismatch.toml --out runs/psmc_fuzzy_mismatch
# jaxsusp tune tuning/psmc_fuzzy_mismatch_fuzzy.toml --out runs/psmc_fuzzy_mismatch_fuzzy
# python3 tuning/fuzzy_premise.py runs/psmc_fuzzy_mismatch runs/psmc_fuzzy_mismatch_fuzzy --out tuning/results/preview
# ```

# %%
fuzzy = pd.read_csv(os.path.join(RESULTS, "fuzzy_premise.csv"))
fuzzy.groupby(["controller", "fuzzy"], sort=False)[["rate", "comfort", "comfort_iso", "tyre_load_ratio",
                                                    "within_limits"]].mean().round(4)
