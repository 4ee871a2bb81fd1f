# %% [markdown]
# # Monte Carlo sweeps: controllers x roads x speeds
#
# A single random-road run says little: the RMS body acceleration of one 4-second ISO 8608 realisation scatters by
# 5-10 % around its expectation. `jaxsusp.sweep` runs a whole **grid** (controller configurations x road classes x
# speeds x wheel layouts x vehicle variants), each grid point over the same set of road **realisations**, with the
# metrics accumulated inside the jitted rollout, and writes one row per realisation (`results.csv`) and the mean with
# its 95 % confidence interval per grid point (`summary.csv`).
#
# This notebook runs the small sweep `sweeps/smoke.toml` (passive car and ideal Skyhook with two sky-hook dampings,
# ISO classes B and C, 15 and 25 m/s, 8 realisations of 4 s each) and goes through the analysis: distributions,
# confidence intervals, speed dependence, improvement over the passive car, the comfort / road-holding trade-off,
# and why the paired comparison that common random numbers allow needs far fewer realisations. On the command line
# the same is `jaxsusp sweep sweeps/smoke.toml --out DIR` followed by `jaxsusp plot DIR`.

# %%
import os
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")  # before jax
import csv, io, math, tempfile, time
import numpy as np
import jax
jax.config.update("jax_enable_x64", True)          # the sweep file asks for float64
from IPython.display import Image, Markdown, display
from matplotlib.figure import Figure
from jaxsusp import sweep, sweep_plots as sp
from jaxsusp.io import markdown_table

def show(fig):
    """Display a pyplot-free matplotlib Figure as a PNG."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    display(Image(data=buf.getvalue()))

SWEEP = os.path.join("..", "sweeps", "smoke.toml")
out = tempfile.mkdtemp(prefix="jaxsusp-sweep-")
t0 = time.perf_counter()
summary = sweep.run_sweep(SWEEP, out, chunk_size=16, progress=False)
print(f"{len(summary)} grid points on {jax.device_count()} device(s) in {time.perf_counter() - t0:.1f} s -> {out}")
sorted(os.listdir(out))

# %% [markdown]
# The sweep file, copied into the output directory: a list is a grid axis (`classes`, `speeds`, `c_sky`), a scalar
# is fixed. The skyhook table therefore expands into two controller configurations, and the grid has
# 3 configurations x 2 classes x 2 speeds = 12 points, each run over the same 8 road realisations.

# %%
print(open(os.path.join(out, "sweep.toml")).read())

# %% [markdown]
# ## Loading the results
#
# Both files are plain CSV with one header row: `numpy.genfromtxt(..., names=True)` gives a structured array
# (columns by name), `jaxsusp.sweep_plots.load_summary` / `load_results` give lists of dicts. A *line* is one
# controller configuration; `line_labels` names it by the controller label and the parameters that vary within it.

# %%
res = np.genfromtxt(os.path.join(out, "results.csv"), delimiter=",", names=True, dtype=None, encoding="utf-8")
rows = sp.load_summary(out)
labels = np.array(sp.line_labels(sp.load_results(out)))      # per realisation row, aligned with res
LINES = [str(l) for l in dict.fromkeys(labels)]
CLASSES = sorted(set(res["road_class"]), key=lambda c: float(res["gd_n0"][res["road_class"] == c][0]))
SPEEDS = sorted(set(res["speed"].tolist()))
print(res.shape, "realisation rows;", len(rows), "grid points;", "lines:", LINES)
print("diverged realisations:", int(res["diverged"].sum()))
display(Markdown(markdown_table(
    [dict(line=l, **{k: r[k] for k in ("road_class", "speed", "n", "heave_acc_rms_mean", "heave_acc_rms_std",
                                       "tyre_load_ratio_mean")}) for l, r in zip(sp.line_labels(rows), rows)],
    ["line", "road_class", "speed", "n", "heave_acc_rms_mean", "heave_acc_rms_std", "tyre_load_ratio_mean"])))

# %% [markdown]
# ## Distribution over the road realisations
#
# Each box is one grid point: the per-realisation RMS heave acceleration of the body centre over 8 roads, the
# dots the realisations themselves. The spread is the road-to-road variability
# of a finite-length record; it shrinks as 1/sqrt(duration) for a longer run. Skyhook roughly halves the body
# acceleration on both classes.

# %%
colors = {l: f"C{i}" for i, l in enumerate(LINES)}
fig = Figure(figsize=(11, 4.2), dpi=110, layout="constrained")
axes = fig.subplots(1, len(CLASSES), squeeze=False)[0]
rng = np.random.default_rng(0)
for ax, c in zip(axes, CLASSES):
    pos, ticks = 0, []
    for s in SPEEDS:
        for l in LINES:
            v = res["heave_acc_rms"][(res["road_class"] == c) & (res["speed"] == s) & (labels == l)]
            ax.boxplot([v], positions=[pos], widths=0.6, patch_artist=True, showfliers=False,
                       boxprops=dict(facecolor=colors[l], alpha=0.35), medianprops=dict(color="k"))
            ax.plot(pos + rng.uniform(-0.15, 0.15, v.size), v, ".", color=colors[l], ms=5)
            pos += 1
        ticks.append(pos - (len(LINES) + 1) / 2)
        pos += 1
    ax.set_xticks(ticks, [f"{s:g} m/s" for s in SPEEDS])
    ax.set_title(f"class {c}")
    ax.set_ylabel("RMS heave acceleration [m/s$^2$]")
    ax.set_ylim(bottom=0)
    ax.grid(True, axis="y", alpha=0.3)
for l in LINES:
    axes[-1].plot([], [], "s", color=colors[l], alpha=0.6, label=l)
axes[-1].legend(fontsize="small")
show(fig)

fig = Figure(figsize=(7, 3.5), dpi=110, layout="constrained")
ax = fig.subplots()
sel = (res["road_class"] == CLASSES[-1]) & (res["speed"] == SPEEDS[-1])
bins = np.linspace(0, 1.1 * res["heave_acc_rms"][sel].max(), 25)
for l in LINES:
    ax.hist(res["heave_acc_rms"][sel & (labels == l)], bins=bins, alpha=0.6, color=colors[l], label=l)
ax.set_xlabel("RMS heave acceleration [m/s$^2$]"); ax.set_ylabel("realisations")
ax.set_title(f"class {CLASSES[-1]}, {SPEEDS[-1]:g} m/s"); ax.legend(fontsize="small")
show(fig)

# %% [markdown]
# ## Means with 95 % confidence intervals
#
# `summary.csv` gives, per grid point, the mean over the non-diverged realisations, the sample standard deviation
# and the normal-approximation interval mean +- 1.96 s / sqrt(n). With only n = 8 realisations the Student-t
# quantile t(0.975, 7) = 2.36 would be more honest: the interval below is about 20 % too narrow, so treat it as a
# guide and use more realisations (they cost seconds) for a published number.

# %%
T_975_7 = 2.3646
fig = Figure(figsize=(8, 4.8), dpi=110, layout="constrained")
ax = fig.subplots()
for y, (l, r) in enumerate(zip(sp.line_labels(rows), rows)):
    m, lo, hi = r["heave_acc_rms_mean"], r["heave_acc_rms_ci95_lo"], r["heave_acc_rms_ci95_hi"]
    t_half = T_975_7 * r["heave_acc_rms_std"] / math.sqrt(r["n"])
    ax.errorbar([m], [y], xerr=[[t_half], [t_half]], fmt="none", ecolor=colors[l], alpha=0.35, elinewidth=6)
    ax.errorbar([m], [y], xerr=[[m - lo], [hi - m]], fmt="o", color=colors[l], capsize=3)
ax.set_yticks(range(len(rows)), [f"{l} | {r['road_class']} | {r['speed']:g} m/s" for l, r in zip(sp.line_labels(rows), rows)],
              fontsize="small")
ax.invert_yaxis()
ax.set_xlabel("RMS heave acceleration [m/s$^2$]")
ax.set_title("mean and 95 % CI of the mean\nbars: 1.96 s/sqrt(n) as in summary.csv; shaded: Student t(7)",
             fontsize="medium")
ax.grid(True, axis="x", alpha=0.3)
show(fig)

# %% [markdown]
# ## Speed dependence
#
# On an ISO 8608 road the displacement PSD is Gd(n0) (n/n0)^-2 in spatial frequency n; driven at speed v, the
# temporal PSD is Gd(n0) n0^2 v / f^2, i.e. the road *velocity* is white noise of intensity proportional to v. For a
# linear car every RMS response therefore grows as sqrt(v), and as sqrt(Gd) from class to class (x2 per class).
# The figure is the one `jaxsusp plot` writes; the check below compares the passive car with these laws (the cubic
# spring and the asymmetric damper make it deviate slightly).

# %%
show(sp.metric_vs_speed(rows, "heave_acc_rms"))
mean = {(r["controller"], r.get("ctrl_c_sky"), r["road_class"], r["speed"]): r["heave_acc_rms_mean"] for r in rows}
lo_v, hi_v = SPEEDS[0], SPEEDS[-1]
for c in CLASSES:
    print(f"passive, class {c}: RMS ratio {hi_v:g}/{lo_v:g} m/s = {mean[('passive', None, c, hi_v)] / mean[('passive', None, c, lo_v)]:.3f}"
          f"  (sqrt(v ratio) = {math.sqrt(hi_v / lo_v):.3f})")
print(f"passive, {lo_v:g} m/s: RMS ratio class {CLASSES[-1]}/{CLASSES[0]} = "
      f"{mean[('passive', None, CLASSES[-1], lo_v)] / mean[('passive', None, CLASSES[0], lo_v)]:.3f}  (sqrt(Gd ratio) = 2)")

# %% [markdown]
# ## Improvement over the passive car
#
# The ratio of each configuration's mean to the passive car's mean on the same road class and speed (and layout
# and vehicle variant). Below 1 (blue) is better. Skyhook's comfort gain grows with the road roughness and the speed,
# and the higher sky-hook damping gains more.

# %%
show(sp.improvement_heatmap(rows, "heave_acc_rms"))
table = sp.improvement_table(rows, "heave_acc_rms", "passive")
{line: {f"{c} {s:g} m/s": round(v, 3) for (c, s), v in cells.items()} for line, cells in table.items()}

# %% [markdown]
# ## Comfort against road holding
#
# Every realisation as one point: RMS heave acceleration (comfort) against the RMS dynamic tyre load over the
# static wheel load (road holding; the usual criterion is below 1/3, the dashed line). Ideal Skyhook replaces the
# passive damper's linear term c1 v by a damper to an inertial reference: the body modes (1-2 Hz) are damped far
# better, but the wheel-hop mode (about 10 Hz) loses the damping c1 gave it, so the dynamic tyre load rises. In
# this sweep comfort is bought with road holding, and on class C Skyhook leaves the criterion behind.

# %%
fig = Figure(figsize=(8, 5), dpi=110, layout="constrained")
ax = fig.subplots()
marks = dict(zip(CLASSES, "o^sDv"))
for l in LINES:
    for c in CLASSES:
        sel = (labels == l) & (res["road_class"] == c)
        ax.scatter(res["tyre_load_ratio"][sel], res["heave_acc_rms"][sel], s=18, color=colors[l], marker=marks[c],
                   alpha=0.7, label=f"{l}, class {c}")
ax.axvline(1 / 3, color="0.4", ls="--", lw=1)
ax.set_xlabel("dynamic / static tyre load (RMS, worst corner) [-]")
ax.set_ylabel("RMS heave acceleration [m/s$^2$]")
ax.grid(True, alpha=0.3); ax.legend(fontsize="x-small", ncol=2)
show(fig)


# %% [markdown]
# ## Common random numbers: compare paired
#
# Realisation r of every grid point uses the road noise of the key `fold_in(PRNGKey(seed), r)`: the passive car
# and Skyhook drive over *identical* roads. A rough realisation is rough for both, so their per-realisation values
# are correlated, and the paired difference d_r = x_skyhook,r - x_passive,r has the variance
# var(x_s) + var(x_p) - 2 cov(x_s, x_p), below the var(x_s) + var(x_p) that an unpaired comparison (independent
# roads for the two controllers) would have. The table compares the 95 % interval of the mean difference computed
# both ways for RMS heave acceleration, and how many realisations per controller an unpaired study would need for
# the paired interval's width.

# %%
def paired_vs_unpaired(metric, a, b):
    """Per (class, speed): mean of b - a, the paired and the unpaired 95 % half-widths."""
    out_rows = []
    for c in CLASSES:
        for s in SPEEDS:
            at = (res["road_class"] == c) & (res["speed"] == s) & (res["diverged"] == 0)
            ra, rb = res[at & (labels == a)], res[at & (labels == b)]
            assert np.array_equal(ra["realisation"], rb["realisation"])        # paired by realisation
            xa, xb = ra[metric], rb[metric]
            n = xa.size
            d = xb - xa
            paired = 1.96 * d.std(ddof=1) / math.sqrt(n)
            unpaired = 1.96 * math.sqrt(xa.var(ddof=1) / n + xb.var(ddof=1) / n)
            out_rows.append(dict(road=c, speed=s, n=n, mean_diff=d.mean(), paired_ci=paired, unpaired_ci=unpaired,
                                 corr=np.corrcoef(xa, xb)[0, 1], width_ratio=unpaired / paired,
                                 n_unpaired_equiv=n * (unpaired / paired) ** 2))
    return out_rows

SKY = [l for l in LINES if l.startswith("skyhook")]
print(f"{SKY[0]} minus passive, RMS heave acceleration [m/s^2]")
display(Markdown(markdown_table(paired_vs_unpaired("heave_acc_rms", "passive", SKY[0]),
                                {"road": "class", "speed": "speed [m/s]", "n": "n", "mean_diff": "mean difference",
                                 "paired_ci": "paired +-", "unpaired_ci": "unpaired +-",
                                 "corr": "corr(passive, skyhook)", "width_ratio": "unpaired / paired",
                                 "n_unpaired_equiv": "unpaired n for the same width"}, floatfmt=".3g")))

at = (res["road_class"] == CLASSES[0]) & (res["speed"] == SPEEDS[0])
fig = Figure(figsize=(10, 4), dpi=110, layout="constrained")
axes = fig.subplots(1, 2)
for ax, (a, b) in zip(axes, [("passive", SKY[0]), (SKY[0], SKY[-1])]):
    ax.plot(res["heave_acc_rms"][at & (labels == a)], res["heave_acc_rms"][at & (labels == b)], "o")
    ax.set_xlabel(f"{a}: RMS heave acc. [m/s$^2$]"); ax.set_ylabel(f"{b}: RMS heave acc. [m/s$^2$]")
    ax.grid(True, alpha=0.3)
fig.suptitle(f"the same 8 roads, class {CLASSES[0]}, {SPEEDS[0]:g} m/s: one point per realisation", fontsize="medium")
show(fig)

# %% [markdown]
# How much pairing buys depends on how alike the two responses are. The passive car's heave acceleration is
# dominated by the body resonance (about 1-1.5 Hz), Skyhook's by what the wheel-hop band still transmits: different
# road wavelengths, so their road-to-road fluctuations are only partly correlated, and pairing narrows the interval
# by a factor of only 1-2 (up to about 3 for pitch). Two tunings of the same controller (the two sky-hook
# dampings) respond to the same road features: for pitch, roll, weighted heave and tyre load the paired interval is
# 6-12 times narrower, worth 30-130 times as many unpaired realisations. That is the case that matters most in
# practice: tuning compares near-identical designs, whose differences independent roads would drown.

# %%
comparisons = [("passive", SKY[0]), (SKY[0], SKY[-1])]
table = []
for metric in ("heave_acc_rms", "heave_acc_wk_rms", "pitch_acc_rms", "roll_acc_rms", "tyre_load_ratio"):
    row = dict(metric=metric)
    for a, b in comparisons:
        r = paired_vs_unpaired(metric, a, b)
        row[f"{b} vs {a}"] = float(np.median([x["width_ratio"] for x in r]))
    table.append(row)
print("median over the grid points of (unpaired CI width) / (paired CI width)")
display(Markdown(markdown_table(table, list(table[0]), floatfmt=".2f")))

# %% [markdown]
# ## Resuming, and the figures on disk
#
# Every finished chunk is a file in `chunks/`; rerunning the same command skips them (and an interrupted sweep
# resumes there). The rerun below finds everything done and reassembles identical results. `plot_sweep` (what
# `jaxsusp plot DIR` runs) writes the speed plots and heat maps for the usual comfort and road-holding metrics.

# %%
t0 = time.perf_counter()
again = sweep.run_sweep(SWEEP, out, chunk_size=16, progress=False)
print(f"rerun: {time.perf_counter() - t0:.2f} s, identical summary: {again == summary}")
paths = sp.plot_sweep(out)
[os.path.relpath(p, out) for p in paths]
