# %% [markdown]
# # Reproducing the article's comparison
#
# *Nonlinear Predictive Sliding Mode Control for Active Suspension System* compares a passive car, a Skyhook
# controller and a predictive sliding-mode controller (PSMC) on a 7-DOF nonlinear full car driven over random roads.
# This notebook runs `jaxsusp.reproduce` at a small size (a few roads, a short duration) so that it finishes in about
# a minute; `jaxsusp reproduce --out results` runs the full version (200 roads x 20 s).

# %%
import os, tempfile
import numpy as np
import jax
jax.config.update("jax_enable_x64", True)
import jaxsusp as js
from jaxsusp.reproduce import ReproduceConfig, reproduce

N_ROADS = int(os.environ.get("JAXSUSP_NB_ROADS", "8"))
DURATION = float(os.environ.get("JAXSUSP_NB_DURATION", "8"))
cfg = ReproduceConfig(n_roads=N_ROADS, duration=DURATION, n_psd=min(4, N_ROADS), n_tradeoff=min(8, N_ROADS),
                      tradeoff_R=(1e-3, 0.1, 1.0, 10.0))
out = tempfile.mkdtemp(prefix="jaxsusp-reproduce-")
results = reproduce(out, cfg)
sorted(os.listdir(out))

# %% [markdown]
# ## The table: mean over realisations, 95% interval, ratio to passive, the article's value

# %%
from IPython.display import Markdown, Image, display
display(Markdown(open(os.path.join(out, "table.md")).read()))

# %% [markdown]
# Ratios of RMS body accelerations to the passive car, next to the article's:

# %%
rows = {(r["metric"], r["controller"]): r for r in results["table"]}
for axis in ("heave", "pitch", "roll"):
    m = f"{axis}_acc_rms"
    print(f"{axis:5s}  skyhook {rows[(m, 'skyhook')]['ratio_to_passive']:.2f} (article {rows[(m, 'skyhook')]['article_ratio']:.2f})"
          f"   psmc {rows[(m, 'psmc')]['ratio_to_passive']:.2f} (article {rows[(m, 'psmc')]['article_ratio']:.2f})"
          f"   lqr {rows[(m, 'lqr')]['ratio_to_passive']:.2f}")

# %% [markdown]
# ## Which of the article's claims hold

# %%
display(Markdown(open(os.path.join(out, "summary.md")).read()))

# %% [markdown]
# ## Figures 2-4 (accelerations), 5-8 (deflections), 9 (forces), 10-12 (PSDs)

# %%
for name in ("fig02_heave_acceleration.png", "fig05_suspension_deflection_left.png", "fig09_actuator_forces.png",
             "fig10_heave_psd.png"):
    display(Image(filename=os.path.join(out, name)))

# %% [markdown]
# ## What the article does not show: comfort costs road holding
#
# Sweeping PSMC's force weight R moves it along one curve from the article's comfort to passive-like tyre load.
# The dashed line is the usual road-holding criterion (RMS dynamic tyre load below a third of the static load).

# %%
display(Image(filename=os.path.join(out, "tradeoff_comfort_tyre_load.png")))
curve = results["tradeoff"]["curve"]
list(zip(curve["R_over_T2"], np.round(curve["heave_ratio"], 3), np.round(curve["tyre_ratio"], 3)))

# %% [markdown]
# ## A single case by hand
#
# The same building blocks are available directly: a road, a controller, a rollout, metrics.

# %%
car = js.VehicleParams.paper()
q = js.road.iso8608(jax.random.PRNGKey(0), "C", speed=20.0, duration=6.0, dt=1e-3)
traj = js.simulate(car, js.controllers.psmc(car), q, dt=1e-3)
summary = js.metrics.summary(traj, car, warmup=2.0)
{k: round(float(v), 4) for k, v in summary.items() if k.endswith("_rms")}
