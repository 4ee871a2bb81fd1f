# %% [markdown]
# # Gradient tuning through whole rollouts
#
# Every rollout in `jaxsusp` is a JAX program, so the RMS body acceleration of a car driven over a random road is a
# differentiable function of every number in the vehicle and the controller. `jaxsusp.tune` uses that to tune a
# controller the way one would tune a neural network: a loss built from the ride-comfort and road-holding metrics,
# a fresh batch of ISO 8608 roads every step (stochastic gradients of the *expected* loss), Adam with gradient
# clipping, and a fixed set of held-out roads to check that the gains generalise beyond the roads they were tuned on.
#
# This notebook tunes a deliberately small problem so that it runs in about two minutes on two CPU cores: four
# parameter groups of the article's predictive sliding-mode controller (PSMC) on class C roads at 20 m/s, 4 s per road
# (1 s of warm-up), 8 roads per step, 16 validation roads, 15 steps. The environment variables in the first cell
# make it bigger (e.g. `JAXSUSP_NB_STEPS=60 JAXSUSP_NB_BATCH=64 JAXSUSP_NB_VAL=128 JAXSUSP_NB_DURATION=10
# JAXSUSP_NB_WARMUP=2`, the size of `tuning/psmc_article_road.toml`). On the command line the same kind of run is
# `jaxsusp tune tuning/psmc_article_road.toml --out DIR` (see `tuning/README.md`).

# %%
import os
STEPS = int(os.environ.get("JAXSUSP_NB_STEPS", "15"))          # optimiser steps
BATCH = int(os.environ.get("JAXSUSP_NB_BATCH", "8"))           # training roads per step (fresh every step)
N_VAL = int(os.environ.get("JAXSUSP_NB_VAL", "16"))            # held-out validation roads
DURATION = float(os.environ.get("JAXSUSP_NB_DURATION", "4"))   # seconds per road
WARMUP = float(os.environ.get("JAXSUSP_NB_WARMUP", "1"))       # seconds dropped from the metrics
SPEED = float(os.environ.get("JAXSUSP_NB_SPEED", "20"))        # m/s
LR = float(os.environ.get("JAXSUSP_NB_LR", "0.15"))            # Adam learning rate (relative steps)
EVAL_EVERY = max(1, STEPS // 5)

import dataclasses, io, math, tempfile, time
import numpy as np
import jax
jax.config.update("jax_enable_x64", True)
# the notebook compiles the same programs more than once (tune() and random_search() build their own jitted
# functions, the timing section below builds them again): a persistent compilation cache in a temporary
# directory turns every repeat into a cache hit
if not jax.config.jax_compilation_cache_dir:
    jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="jaxsusp-jit-"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
import jax.numpy as jnp
from IPython.display import Image, Markdown, display
from matplotlib.figure import Figure
import jaxsusp as js
from jaxsusp import controllers, plots, tune
from jaxsusp.tuning import loss as tuning_loss
from jaxsusp.io import markdown_table

def show(fig):
    """Display a pyplot-free matplotlib Figure as a PNG."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    display(Image(data=buf.getvalue()))

T_START = time.perf_counter()

# %% [markdown]
# ## The problem
#
# **Plant.** The article's 7-DOF full car (`VehicleParams.paper()`: body heave, pitch and roll, four wheel hops),
# with its nonlinear elements (cubic spring term, asymmetric quadratic damper) and four force actuators limited to
# 3 kN. The roads are ISO 8608 class C, both tracks independent, the rear wheels on the front wheels' track delayed by
# wheelbase / speed.
#
# **Controller.** The PSMC drives the body's heave, pitch and roll `y = [z, theta, phi]` onto a low-passed copy of the
# wheels' attitude through the sliding variable `sigma = de + k1 e + k0 int(e)`, minimising one step ahead
# `1/2 sigma(t+T)' Q sigma(t+T) + 1/2 u' R u`, plus a fuzzy-adaptive compensation of the model error and a robust
# term with a boundary layer. We tune four of its parameter groups (11 numbers):
#
# | parameter | size | role |
# |---|---|---|
# | `k1` | 3 | sliding-surface gain on the error per output [1/s]: the bandwidth with which the body follows its reference |
# | `R` | 4 | weight of the actuator forces in the one-step cost: large R = a softer, less aggressive control |
# | `eps` | 3 | width of the boundary layer of the robust term per output: wide = smooth, narrow = close to switching (chatter) |
# | `ref_hz` | 1 | cut-off of the reference low-pass [Hz]: how much of the road's slow undulation the body is allowed to follow |
#
# **Loss.** Dimensionless, averaged over the roads of a batch; the passive car scores 1 per comfort term (the formula
# is printed below from `jaxsusp.tuning.loss`'s docstring, so it is the one the library uses):
#
# * three **comfort** terms: the frequency-weighted RMS accelerations that ISO 2631-1 uses for ride comfort (Wk for
#   heave, We for pitch and roll), each divided by the passive car's value at the same speed (the *passive
#   reference*, measured by `make_problem` on the validation roads);
# * **travel**: the RMS over time of the suspension deflection beyond the 80 mm limit (worst corner), relative to the
#   limit, squared: the car must not hit its bump stops;
# * **tyre**: the worst corner's RMS dynamic tyre load over the static load, beyond the bound 1/3, smoothed by a
#   softplus: 1/3 is the usual road-holding criterion (with Gaussian loads the wheel load falls to zero, i.e. the tyre
#   leaves the road, with a probability of about 0.1 %);
# * **force**: the RMS actuator force beyond the 3 kN limit (zero here: the controller saturates its own output at
#   3 kN; it matters for controllers without a limit).
#
# The penalties are (nearly) zero while the car stays inside its limits and grow quadratically beyond: an excess of
# 10 % of a limit costs 1, as much as one comfort term of the passive car.

# %%
problem = tune.make_problem("psmc", ("k1", "R", "eps", "ref_hz"), road_class="C", speeds=(SPEED,),
                            duration=DURATION, warmup=WARMUP, batch=BATCH, n_val=N_VAL, seed=0)
print("tuned:", problem.names, " family:", problem.family, " roads: class", problem.road_class, "at",
      problem.speeds, "m/s,", problem.duration, "s each, dt =", problem.dt, "s")
print("loss weights and limits:", problem.weights)
print("the loss (jaxsusp/tuning/loss.py):", tuning_loss.__doc__.split("::", 1)[1].split("with the smooth", 1)[0].rstrip())
print("passive reference (ISO-weighted RMS on the validation roads):",
      {a: round(v[SPEED], 4) for a, v in problem.reference.items()}, "(m/s^2, rad/s^2)")
pair0 = (problem.base_vehicle, problem.base_controller)
start = {n: np.asarray(tune.parameter_value(pair0, n)) for n in problem.names}
for n, v in start.items():
    print(f"  start {n:7s} = {np.array2string(v, precision=4)}")

# %% [markdown]
# ### Parameter transforms
#
# The optimiser never sees the physical parameters. Each positive parameter is written as `p = p0 softplus(r + c)`
# with `softplus(c) = 1`, so the optimiser's variable `r` starts at 0 for every parameter and a step in `r` is a
# *relative* change of `p`: an Adam learning rate of 0.15 (the default here) moves a gain by roughly 15 % per step whatever its unit
# (k1 is ~4 1/s, R ~4e-7), and no step can make a gain negative or zero. For large `r` the map becomes linear
# (`p ~ p0 (r + c)`), for very negative `r` it decays exponentially towards 0. Parameters that may take either sign
# (the fuzzy membership centres) are shifted additively instead, `p = p0 + span r`, on the scale of their largest
# magnitude. `tune.apply(problem, raw)` maps the raw variables to the tuned `(vehicle, controller)`.

# %%
r = np.linspace(-3, 3, 121)
C0 = math.log(math.e - 1)
fig = Figure(figsize=(6.5, 3.2), dpi=110, layout="constrained")
ax = fig.subplots()
ax.plot(r, np.log1p(np.exp(r + C0)), label="p / p0 = softplus(r + c)   (positive parameters)")
ax.plot(r, np.exp(r), ":", color="0.5", label="exp(r) for comparison")
ax.axhline(1, color="0.6", lw=0.8); ax.axvline(0, color="0.6", lw=0.8)
ax.set_xlabel("raw optimiser variable r"); ax.set_ylabel("p / p0"); ax.set_ylim(0, 5)
ax.grid(True, alpha=0.3); ax.legend(fontsize="small")
show(fig)
raw0 = tune.initial_raw(problem)
print({n: v.shape for n, v in raw0.items()}, "->", sum(v.size for v in raw0.values()), "scalar parameters")
veh, ctrl = tune.apply(problem, {n: jnp.full_like(v, 0.5) for n, v in raw0.items()})
print("raw = +0.5 everywhere gives k1 =", np.asarray(ctrl.k1).round(3), f"({float(ctrl.k1[0] / start['k1'][0]):.3f} x start)")

# %% [markdown]
# ### The starting point: the article's PSMC on the validation roads
#
# `tune.Tuner` holds the compiled loss and the held-out roads (generated inside the rollout from a fixed key, the same
# for every run with this seed). Splitting the loss into its terms (by evaluating it with one weight at a time) shows
# where the article's tuning stands: it is excellent for comfort, but its dynamic tyre load is about twice the 1/3
# criterion, and that penalty dominates the loss. The PSMC buys its comfort by cancelling the suspension forces,
# which also removes the damping of the wheel-hop mode (about 10 Hz), so the wheels bounce on the road.

# %%
tuner = tune.Tuner(problem)
TERMS = ("heave", "pitch", "roll", "travel", "tyre", "force")

def loss_terms(raw):
    """Validation loss split into its terms (one weight on at a time), plus the per-road mean metrics."""
    loss, m = tuner.value(raw, tuner.val_stream, tuner.val_scale)
    w0 = problem.weights
    terms = {}
    for k in TERMS:
        w = dataclasses.replace(w0, **{t: (getattr(w0, t) if t == k else 0.0) for t in TERMS})
        terms[k] = float(tune.loss_from_metrics(dataclasses.replace(problem, weights=w), m, tuner.val_scale))
    return float(loss), terms, {k: float(np.nanmean(np.asarray(v))) for k, v in m.items()}

t0 = time.perf_counter()
loss0, terms0, m0 = loss_terms(raw0)
print(f"validation loss of the article's parameters: {loss0:.3f}  (compiled and run in {time.perf_counter() - t0:.1f} s)")
display(Markdown(markdown_table([dict(term=k, value=v) for k, v in terms0.items()] + [dict(term="sum", value=sum(terms0.values()))],
                                ["term", "value"], floatfmt=".4g")))
print(f"tyre load ratio {m0['tyre_load_ratio']:.3f} (bound 1/3), peak travel {1e3 * m0['susp_defl_peak']:.1f} mm, "
      f"RMS force {m0['force_rms']:.0f} N")

# %% [markdown]
# ## Tuning
#
# `tune.tune` runs the optimisation: every step draws `BATCH` new roads (a new key per step), computes the loss and its
# gradient over the batch, clips the gradient's global norm to 1 and takes an Adam step; every `eval_every` steps it
# evaluates the held-out roads. With an output directory it writes `checkpoint.npz` every few steps, and calling it
# again with the same arguments resumes from there. `mode="auto"` times one gradient in reverse mode before the first
# step, and one in forward mode where that can be faster (not here: forward mode costs at least one more pass per tuned
# scalar, and these are 11), and keeps the faster (see the last section).

# %%
out = tempfile.mkdtemp(prefix="jaxsusp-tune-")
t0 = time.perf_counter()
res = tune.tune(problem, STEPS, out, learning_rate=LR, mode="auto", eval_every=EVAL_EVERY, progress=False)
t_tune = time.perf_counter() - t0
print(f"{STEPS} steps in {t_tune:.1f} s (compilation included); gradient mode chosen: {res['mode']}; "
      f"timed gradients: {({k: round(v, 3) for k, v in res['timings'].items()} if res['timings'] else None)} s"
      + (f"; {res['mode_note']}" if res["mode_note"] else ""))
print("files:", sorted(os.listdir(out)))
hist = res["history"]
show(plots.loss_curves([h["step"] for h in hist], [h["train"] for h in hist],
                       [(0, res["before"]["loss"])] + [(h["step"], h["val"]) for h in hist if "val" in h],
                       title=f"PSMC, tuning {', '.join(problem.names)}: class {problem.road_class}, {SPEED:g} m/s"))

# %% [markdown]
# The training curve is noisy because each step sees different roads (a rough batch is rough for every parameter
# value, so the loss of one batch says more about the roads than about the step); the validation curve, always on the
# same held-out roads, is the one to read. In the default run it falls by about a third, almost all of it from the
# tyre-load penalty.
#
# ### Before and after, on the validation roads
#
# The means over the held-out roads of the comfort terms (ISO-weighted and unweighted RMS accelerations), road holding
# (worst corner's RMS dynamic tyre load / static load), suspension travel and actuator force, for the passive car,
# the article's PSMC and the tuned PSMC.

# %%
m_pass_roads = tune.evaluate(problem, problem.base_vehicle, controllers.passive(), tuner.val_stream)
m_pass = {k: float(np.nanmean(np.asarray(v))) for k, v in m_pass_roads.items()}
m_pass["loss"] = float(tune.loss_from_metrics(problem, m_pass_roads, tuner.val_scale))
loss1, terms1, m1 = loss_terms(res["raw"])
ROWS = [("loss", "loss [-]"), ("heave_acc_wk_rms", "heave acc. RMS, Wk [m/s^2]"),
        ("pitch_acc_we_rms", "pitch acc. RMS, We [rad/s^2]"), ("roll_acc_we_rms", "roll acc. RMS, We [rad/s^2]"),
        ("heave_acc_rms", "heave acc. RMS [m/s^2]"), ("pitch_acc_rms", "pitch acc. RMS [rad/s^2]"),
        ("roll_acc_rms", "roll acc. RMS [rad/s^2]"), ("tyre_load_ratio", "dyn. tyre load / static (RMS) [-]"),
        ("susp_defl_peak", "peak suspension travel [m]"), ("travel_excess_rms", "travel beyond 80 mm (RMS) [m]"),
        ("force_rms", "actuator force RMS [N]"), ("force_peak", "actuator force peak [N]")]
table = []
for k, label in ROWS:
    b, a = res["before"][k], res["after"][k]
    table.append(dict(metric=label, passive=m_pass.get(k, math.nan), article=b, tuned=a,
                      ratio=a / b if b else math.nan))
display(Markdown(markdown_table(table, {"metric": "metric (mean over the validation roads)", "passive": "passive",
                                        "article": "PSMC, article", "tuned": "PSMC, tuned", "ratio": "tuned / article"},
                                floatfmt=".4g")))
display(Markdown(markdown_table([dict(term=k, article=terms0[k], tuned=terms1[k]) for k in TERMS],
                                {"term": "loss term", "article": "article", "tuned": "tuned"}, floatfmt=".4g")))
assert abs(loss1 - res["after"]["loss"]) < 1e-9 * max(1.0, abs(loss1))
for n in problem.names:
    tuned = np.asarray(tune.parameter_value((res["vehicle"], res["controller"]), n))
    print(f"{n:7s} start {np.array2string(start[n], precision=4):40s} tuned {np.array2string(tuned, precision=4)}")

# %% [markdown]
# The passive car's loss is 3 by construction (three comfort terms of 1 each on the roads that define the
# reference, no penalty active): its RMS dynamic tyre load is well below the criterion, because its damper damps the
# wheel hop. A travel excess of 1e-15 m is zero: a tiny constant under the square root keeps it differentiable.
#
# In the default run (15 steps) the tuner lowered the sliding gains `k1` about five-fold and widened the boundary
# layers `eps` about 2.7-fold. Both make the law react less sharply to fast tracking errors, which the wheel hop
# excites, so the actuators pump less energy into the wheel-hop mode and the dynamic tyre load falls. It also lowered
# the reference cut-off `ref_hz` (0.7 Hz to about 0.4 Hz): the body follows less of the road's long waves, which helps pitch and roll comfort
# and costs suspension travel. Heave comfort gets a little worse while pitch and roll get better, and the tyre-load
# ratio, though lower, is still far above 1/3. These four parameter groups can only soften the law; they cannot give
# the wheels back the damping that the law takes away. `tuning/psmc_article_road.toml` therefore also tunes the
# `groundhook` term (wheel damping `c_g dzu`, starting from 200 N s/m), which acts on the wheel hop directly.
#
# ## One validation road, simulated before and after
#
# `jaxsusp.simulate` records the whole time history (the tuning itself only ever accumulates metrics inside the
# rollout). Validation road `i` is generated from the i-th key of the validation key split; `jaxsusp.road.iso8608` with
# that key produces the same road as an array (its noise blocks are those of the in-rollout stream), so the
# trajectory's RMS matches the streaming metric of that road.

# %%
i_road = 0
key = jax.random.split(tune.validation_key(problem), problem.n_val)[i_road]
car = problem.base_vehicle
q = js.road.iso8608(key, problem.road_class, SPEED, DURATION, problem.dt, wheelbase=float(car.a + car.b))
veh_t, ctrl_t = tune.apply(problem, res["raw"])
t0 = time.perf_counter()
traj = {"passive": js.simulate(car, controllers.passive(), q, problem.dt),
        "PSMC, article": js.simulate(car, problem.base_controller, q, problem.dt),
        "PSMC, tuned": js.simulate(veh_t, ctrl_t, q, problem.dt)}
print(f"3 simulations in {time.perf_counter() - t0:.1f} s")
keep = np.asarray(traj["passive"].t) >= WARMUP
_, m_road = tuner.value(res["raw"], tuner.val_stream, tuner.val_scale)
rms_traj = float(np.sqrt(np.mean(np.asarray(traj["PSMC, tuned"].body_accel)[keep, 0] ** 2)))
print(f"tuned PSMC on validation road {i_road}: RMS heave acc. from the trajectory {rms_traj:.5f} m/s^2, "
      f"streaming metric {float(m_road['heave_acc_rms'][i_road]):.5f} m/s^2")

static = np.asarray(car.static_wheel_load())
series = {name: {"heave acc.": np.asarray(tr.body_accel)[:, 0],
                 "FL tyre load / static": float(car.kt) * np.asarray(tr.tyre_deflection)[:, 0] / static[0],
                 "FL travel": 1e3 * np.asarray(tr.suspension_deflection)[:, 0],
                 "FL force": np.asarray(tr.u)[:, 0]} for name, tr in traj.items()}
show(plots.time_histories(np.asarray(traj["passive"].t), series, list(series["passive"]),
                          {"heave acc.": "m/s$^2$", "FL tyre load / static": "-", "FL travel": "mm", "FL force": "N"},
                          title=f"validation road {i_road}, class {problem.road_class}, {SPEED:g} m/s", warmup=WARMUP))

# %% [markdown]
# In the time histories the PSMC's front-left dynamic tyre load swings past -1 times the static load now and
# then: there a real tyre would leave the road (the model's linear tyre never lifts off, it just pulls). The tuned
# controller spends more travel and sometimes more force on the same road.
#
# ### Spectra of the body accelerations
#
# Welch power spectral densities of heave, pitch and roll acceleration after the warm-up. The shaded bands are the
# body band (0-5 Hz: the body's heave, pitch and roll modes near 1-1.5 Hz, and the lower half of the 4-8 Hz range where
# humans are most sensitive to vertical vibration) and the wheel-hop band (10-20 Hz: the unsprung masses bouncing on the tyre
# stiffness near 10-12 Hz). The table integrates the PSDs over both bands. A 3 s record gives a coarse spectrum
# (about 1 Hz resolution); longer roads (`JAXSUSP_NB_DURATION`) refine it.

# %%
fs = 1.0 / problem.dt
n = int(keep.sum())
nperseg = int(min(4096, 2 ** int(np.log2(n / 2.5))))
BANDS = ((0.0, 5.0), (10.0, 20.0))
AXES = (("heave", "(m/s$^2$)$^2$/Hz"), ("pitch", "(rad/s$^2$)$^2$/Hz"), ("roll", "(rad/s$^2$)$^2$/Hz"))
band_rows = []
for j, (axis, unit) in enumerate(AXES):
    psd = {}
    for name, tr in traj.items():
        f, p = js.metrics.welch(np.asarray(tr.body_accel)[keep, j], fs=fs, nperseg=nperseg)
        psd[name] = np.asarray(p)
    f = np.asarray(f)
    df = f[1] - f[0]
    fig = plots.psd_comparison(f, psd, bands=BANDS, ylabel=f"{axis} acc. PSD [{unit}]",
                               title=f"{axis} acceleration, validation road {i_road} (nperseg {nperseg}, {df:.2f} Hz bins)")
    shown = np.concatenate([p[(f > 0) & (f <= 30.0)] for p in psd.values()])   # y range of the plotted band only
    fig.axes[0].set_ylim(0.5 * shown[shown > 0].min(), 2.0 * shown.max())
    show(fig)
    for lo, hi in BANDS:
        sel = (f >= lo) & (f < hi)
        band_rows.append(dict(axis=axis, band=f"{lo:g}-{hi:g} Hz",
                              **{name: float(np.sqrt(np.sum(p[sel]) * df)) for name, p in psd.items()}))
display(Markdown(markdown_table(band_rows, ["axis", "band"] + list(traj), floatfmt=".3g")))

# %% [markdown]
# ## Is the gradient worth it? A gradient-free baseline
#
# `tune.random_search` draws candidates around the start (raw ~ N(0, 1): every parameter scaled by a factor
# between about 0.5 and 1.7 at one standard deviation, 0.2 and 2.6 at two), evaluates each on its own fresh training batch - the same roads the gradient run saw at
# the same step, so both use the same number of rollouts - and keeps the candidate with the lowest training loss. In
# the figure the gradient run's curves are solid, random search's running-best training loss dashed, and its chosen
# candidate's validation loss is the square. Note that a random search picks its best on *noisy* training losses
# (each candidate on different roads), so its running best is optimistic: a candidate that happened to meet a smooth
# batch wins; the validation point is the honest number. A gradient step costs a few forward passes, a random
# candidate one: per unit of compute the baseline gets more, not fewer, tries. In the default run it still ends
# clearly behind the gradient run on the validation roads; with 11 parameters, a handful of random draws rarely lands
# near a good direction, while the gradient gives one at every step.

# %%
t0 = time.perf_counter()
rs = tune.random_search(problem, STEPS, spread=1.0, seed=1)
t_rs = time.perf_counter() - t0
print(f"random search: {STEPS} candidates in {t_rs:.1f} s; validation loss of its best {rs['val']:.3f}; "
      f"gradient descent: {res['after']['loss']:.3f}; article's parameters: {res['before']['loss']:.3f}")
fig = plots.loss_curves([h["step"] for h in hist], [h["train"] for h in hist],
                        [(0, res["before"]["loss"])] + [(h["step"], h["val"]) for h in hist if "val" in h],
                        others={"random search: best training loss so far": ([h["step"] for h in rs["history"]],
                                                                             [h["train"] for h in rs["history"]])},
                        title=f"gradient descent vs random search, {STEPS} batches of {BATCH} roads each")
ax = fig.axes[0]
ax.lines[-1].set_color("tab:green")
ax.plot([STEPS], [rs["val"]], "s", color="tab:green", markersize=8, label="random search: validation of its best")
ax.legend(loc="upper right", fontsize="small")
show(fig)

# %% [markdown]
# ## Forward or reverse mode?
#
# `tune.gradient(problem, raw, stream, scale, mode)` differentiates the batch loss either way:
#
# * **reverse mode** (`jax.value_and_grad`) runs the rollout forward, then backwards through time. Storing every one
#   of the thousands of integration steps would take memory proportional to the road length, so the scan is
#   *checkpointed*: only the state at every `checkpoint_every` (default 200) steps is kept, and each chunk is
#   recomputed during the backward pass. Cost: a few forward passes, **independent of the number of parameters**.
#   (With `truncate=True` the gradient is also cut at every chunk boundary - truncated backpropagation through time,
#   cheaper and more stable for very long or chaotic horizons, but biased.)
# * **forward mode** (`jax.jvp`, one tangent per scalar parameter, vmapped) carries the tangents alongside the state
#   through the same single forward pass. It **needs no stored trajectory at all** (memory independent of the road length), but costs about
#   one forward pass **per scalar parameter**.
#
# So forward mode wins for one or two parameters (a sky-hook damping), reverse mode for many (the 60 fuzzy membership
# centres and widths); in between the answer depends on the machine, and `mode="auto"` (what `tune` and the recipes
# use by default) measures the reverse-mode gradient after compiling, and the forward mode too unless its floor of
# one pass per scalar already loses, and keeps the faster. Below both modes are timed once
# for this problem, against one plain evaluation of the loss on the same batch, and checked against each other.

# %%
stream, scale = tune.draw_roads(problem, tune.training_key(problem, 0), problem.batch)
value, grad = tuner.value, tuner.grads       # the tuner's compiled loss and gradients (one per mode)

def timed(f):
    jax.block_until_ready(f(res["raw"], stream, scale))        # compile (or load from the cache) and warm up
    t = time.perf_counter()
    out_ = jax.block_until_ready(f(res["raw"], stream, scale))
    return out_, time.perf_counter() - t

(_, _), t_val = timed(value)
timings, grads = {}, {}
for m in ("reverse", "forward"):
    (_, grads[m]), timings[m] = timed(grad[m])
n_par = sum(v.size for v in raw0.values())
display(Markdown(markdown_table(
    [dict(what="loss only (one forward pass)", seconds=t_val, ratio=1.0)]
    + [dict(what=f"{m} mode gradient", seconds=timings[m], ratio=timings[m] / t_val) for m in timings],
    {"what": f"{problem.batch} roads x {DURATION:g} s, {n_par} scalar parameters", "seconds": "seconds",
     "ratio": "x forward pass"}, floatfmt=".3g")))
diff = max(float(jnp.max(jnp.abs(grads["reverse"][k] - grads["forward"][k]))) /
           max(float(jnp.max(jnp.abs(grads["reverse"][k]))), 1e-300) for k in grads["reverse"])
print(f"auto would choose: {min(timings, key=timings.get)} (tune() chose {res['mode']}); "
      f"largest relative difference between the two gradients: {diff:.1e}")
print(f"notebook total: {time.perf_counter() - T_START:.0f} s")

# %% [markdown]
# ## Robust tuning: a spread of actuator lags
#
# The run above tuned the PSMC on one plant, the article's car with ideal actuators. Real actuators lag their command
# (a first-order lag `tau dU/dt = U_c - U`, `VehicleParams.actuator_tau`), and a law that cancels forces at 10 Hz is
# sensitive to that. `make_problem(..., variants=...)` tunes against several plants at once: every combination of the
# listed `VehicleParams` values drives an equal share of every batch and of the validation roads, each against its own
# passive car, while the controller keeps its design for the nominal car (here: it does not know about the lag). A
# recipe's `[variants]` table is the same on the command line. Below, the same four parameter groups are tuned over
# ideal actuators and a 20 ms lag, with the same steps and batch size as above, and three controllers are compared on
# the variants' validation roads: the article's parameters, the nominally tuned ones (from the run above) and the
# robustly tuned ones. `Tuner.validation_by_variant` gives the numbers per plant.

# %%
LAGS = (0.0, 0.02)                                            # actuator time constants [s]; 0: ideal
robust = tune.make_problem("psmc", problem.names, road_class="C", speeds=(SPEED,), duration=DURATION, warmup=WARMUP,
                           batch=BATCH, n_val=N_VAL, seed=0, variants=(("actuator_tau", LAGS),))
t0 = time.perf_counter()
res_rob = tune.tune(robust, STEPS, learning_rate=LR, mode="reverse", eval_every=STEPS, progress=False)
print(f"robust tuning: {STEPS} steps over {len(LAGS)} plants in {time.perf_counter() - t0:.1f} s")
tuner_rob = tune.Tuner(robust)
rows = []
for label, raw in (("article", raw0), ("tuned on the ideal car", res["raw"]), ("tuned on both plants", res_rob["raw"])):
    for row in tuner_rob.validation_by_variant(raw):
        rows.append(dict(controller=label, tau_ms=1e3 * row["actuator_tau"], loss=row["loss"],
                         heave=row["heave_ratio"], pitch=row["pitch_ratio"], roll=row["roll_ratio"],
                         tyre=row["tyre_load_ratio"], travel_mm=1e3 * row["susp_defl_peak"]))
display(Markdown(markdown_table(rows, {"controller": "controller", "tau_ms": "actuator lag [ms]", "loss": "loss",
                                       "heave": "heave Wk / passive", "pitch": "pitch We / passive",
                                       "roll": "roll We / passive", "tyre": "tyre load ratio",
                                       "travel_mm": "peak travel [mm]"}, floatfmt=".3g")))
mean_loss = {label: np.mean([r["loss"] for r in rows if r["controller"] == label]) for label in dict.fromkeys(r["controller"] for r in rows)}
print("mean loss over the plants:", {k: round(float(v), 3) for k, v in mean_loss.items()})

# %% [markdown]
# Read the lagged rows. In the default run (15 steps of 8 roads, 4 s each) a 20 ms lag took the article's law from 0.40
# to 1.9 times the passive car's weighted heave - worse than no control - while its tyre load fell; the nominally tuned
# law kept little more of its comfort on the lagged plant (1.7 x passive), and the run tuned on both plants gave up
# some comfort on the ideal plant (0.49 against 0.44) to get the lagged car down to 1.2 x passive, the lowest mean loss
# of the three. At this size the ranking can change with the seed; the full-size experiment is
# `tuning/psmc_robust_lag.toml` (three lags, 36 roads per step). The README's "Actuator bandwidth" section compares it
# with a law that predicts the lag (`psmc(car)` on a car with `actuator_tau`), tuned at one lag: there the robust run
# bought no measurable gain over it. And
# `tuning/robustness.py` evaluates finished runs on plants they were not tuned on.

# %% [markdown]
# ## From here
#
# * The same run as a file: a recipe (`[tune]`, `[controller]`, `[roads]`, `[loss]` tables, see `tuning/README.md`)
#   and `jaxsusp tune RECIPE --out DIR`, which writes `tuned_parameters.json`, `loss_curves.png`,
#   `before_after.csv/.md` and resumes from `DIR/checkpoint.npz` when rerun (a changed recipe's checkpoint is
#   refused); `tune.load_tuned(DIR)` rebuilds the tuned `(vehicle, controller)` from `tuned_parameters.json`.
# * `jaxsusp tune RECIPE --pareto --out DIR` tunes every controller family (passive damper, Skyhook, LQR, PSMC) at
#   several tyre-load bounds and draws the comfort / road-holding fronts: controllers compared at *equal* road holding,
#   which a comparison at one hand-picked parameter set cannot do.
# * More roads per step lower the gradient noise (its standard deviation falls as 1/sqrt(batch)); more validation
#   roads narrow the confidence in the before/after comparison; longer roads reduce the bias of the warm-up.
