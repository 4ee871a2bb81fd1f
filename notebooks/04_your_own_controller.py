# %% [markdown]
# # Your own controller, end to end
#
# A controller you write gets everything a built-in one gets. This notebook takes one written outside the package,
# `hybrid_hook.py` next to it (a hybrid skyhook-groundhook law with one pair of gains per corner, in about twenty lines of
# code),
# and runs it through all of `jaxsusp`:
#
# 1. the module: the class and its factory, built for the article's car;
# 2. a Monte Carlo comparison over 256 ISO 8608 class C roads against the passive car and the built-in Skyhook;
# 3. the gradient of a comfort / road-holding loss with respect to the eight gains, through the whole rollout;
# 4. a tuning run, `jaxsusp tune hybrid_hook_tune.toml`, and the tuned controller loaded back;
# 5. a sweep, `jaxsusp sweep hybrid_hook_sweep.toml`, with the controller named by its import path next to the
#    built-in ones.
#
# The contract the module follows is on the docs page *Your own controller* (`docs/your-controller.md`); how recipes
# and sweeps name it, in *Naming your own controller* (`docs/controllers.md`). The environment variables of the first
# cell set the sizes: `JAXSUSP_NB_ROADS` (256), `JAXSUSP_NB_GRAD_ROADS` (32), `JAXSUSP_NB_DURATION` (10 s) and
# `JAXSUSP_NB_WARMUP` (2 s) for sections 2 and 3; the recipes of sections 4 and 5 run as shipped unless
# `JAXSUSP_NB_TUNE_STEPS`, `JAXSUSP_NB_TUNE_ROADS`, `JAXSUSP_NB_SWEEP_ROADS`, `JAXSUSP_NB_RECIPE_DURATION` or
# `JAXSUSP_NB_RECIPE_WARMUP` are set, in which case a copy with those sizes runs from a temporary folder, next to a copy
# of the module. Everything the commands write goes to a temporary folder.

# %%
import os
N_ROADS = int(os.environ.get("JAXSUSP_NB_ROADS", "256"))          # roads of the comparison (section 2)
N_GRAD = int(os.environ.get("JAXSUSP_NB_GRAD_ROADS", "32"))       # roads of the differentiated loss (section 3)
DURATION = float(os.environ.get("JAXSUSP_NB_DURATION", "10"))     # seconds per road (sections 2, 3)
WARMUP = float(os.environ.get("JAXSUSP_NB_WARMUP", "2"))          # seconds dropped from the metrics
SPEED, DT = 20.0, 1e-3                                            # m/s, s
_knob = lambda name: os.environ.get(f"JAXSUSP_NB_{name}")         # unset: the recipe's own size
TUNE_SIZES = dict(steps=_knob("TUNE_STEPS"), batch=_knob("TUNE_ROADS"), validation=_knob("TUNE_ROADS"),
                  duration=_knob("RECIPE_DURATION"), warmup=_knob("RECIPE_WARMUP"))
SWEEP_SIZES = dict(realisations=_knob("SWEEP_ROADS"), duration=_knob("RECIPE_DURATION"),
                   warmup=_knob("RECIPE_WARMUP"))

import re, shutil, tempfile, time
import numpy as np
import jax
jax.config.update("jax_enable_x64", True)       # as the jaxsusp command runs
import jax.numpy as jnp
from IPython.display import Image, Markdown, display
import jaxsusp as js
from jaxsusp import sweep_plots, tune
from jaxsusp.io import markdown_table

HERE = os.getcwd()                              # the notebook's folder: hybrid_hook.py and its recipes
RUNS = tempfile.mkdtemp(prefix="jaxsusp-nb04-")  # every output of this notebook
CORNERS = ("FL", "FR", "RL", "RR")

def show(fig):
    """Display a pyplot-free matplotlib Figure as a PNG."""
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    display(Image(data=buf.getvalue()))

def jaxsusp_command(*args):
    """Run the command `jaxsusp ARGS` in the notebook's folder, in this Python (`jaxsusp.cli.main` is the
    console command: `!jaxsusp ARGS` in a cell runs the same in a new process); its standard output."""
    import contextlib, io
    from jaxsusp import cli
    print("$ jaxsusp", " ".join(args))
    t0, out, here = time.perf_counter(), io.StringIO(), os.getcwd()
    try:
        os.chdir(HERE)
        with contextlib.redirect_stdout(out):
            code = cli.main(list(args))
    finally:
        os.chdir(here)
    if code:
        raise RuntimeError(f"jaxsusp {' '.join(args)} failed ({code}):\n{out.getvalue()}")
    print(f"({time.perf_counter() - t0:.1f} s)")
    return out.getvalue()

def recipe_at_size(name, sizes):
    """The shipped recipe `name` if no size knob is set; else a copy with those sizes in a temporary folder
    next to a copy of the module (a recipe's import path is looked up in the recipe's folder first)."""
    sizes = {k: v for k, v in sizes.items() if v is not None}
    if not sizes:
        return name
    folder = tempfile.mkdtemp(prefix="recipes-", dir=RUNS)
    shutil.copy(os.path.join(HERE, "hybrid_hook.py"), folder)
    text = open(os.path.join(HERE, name), encoding="utf-8").read()
    for key, value in sizes.items():
        value = float(value) if key in ("duration", "warmup") else int(value)
        text, n = re.subn(rf"(?m)^{key}\s*=.*$", f"{key} = {value!r}", text)
        assert n == 1, (name, key)
    path = os.path.join(folder, name)
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
    print(f"{name} at the sizes {sizes}: {path}")
    return path

T_START = time.perf_counter()

# %% [markdown]
# ## 1. The module
#
# `hybrid_hook.py` is an ordinary Python file, not part of the package, using only public names. Its law, per corner
# i (FL, FR, RL, RR):
#
# `U_i = -c_sky_i dz_i + c_gnd_i dzu_i`, saturated at `u_max`,
#
# with `dz_i` the absolute vertical velocity of body corner i and `dzu_i` that of wheel i. The actuator force pushes the
# body up and the wheel down, so the first term is a damper from the body corner to the sky (comfort) and the second
# one from the wheel to the ground (road holding: it damps the wheel hop). The controller computes the corner velocities
# from the body's heave, pitch and roll rates with its *own* model of the car (`model`, a `VehicleParams` field, and
# `jaxsusp.model.corner_heights`), never the plant's.
#
# What makes it a controller: subclassing `jaxsusp.controllers.Controller` makes it a frozen dataclass and a JAX
# pytree; `param(shape=(4,))` fields are traced leaves (batched, differentiated, tuned), one number per corner;
# `update(state, obs)` returns the four forces, with every array *batch-last* (a `(4,)` gain arrives as `(4, B)`); the
# factory `hybrid(car, **options)` is what recipes and sweeps call, by the import path `"hybrid_hook:hybrid"`.

# %%
source = open(os.path.join(HERE, "hybrid_hook.py"), encoding="utf-8").read()
display(Markdown(f"```python\n{source}\n```"))
import hybrid_hook                              # the notebook's folder is on sys.path

car = js.VehicleParams.paper()                  # the article's car: the plant, and the controller's model
ctrl = hybrid_hook.hybrid(car, c_sky=2500.0, c_gnd=300.0, u_max=3000.0)
print(type(ctrl).__name__, "| name:", ctrl.name, "| c_sky:", ctrl.c_sky, "| c_gnd:", ctrl.c_gnd, "| u_max:", ctrl.u_max)
print("per-corner gains too:", hybrid_hook.hybrid(car, c_sky=[3000.0, 3000.0, 2000.0, 2000.0]).c_sky)
print("what a recipe can tune (tune.tunable_names):", ", ".join(tune.tunable_names("hybrid_hook:hybrid", ctrl)))

# %% [markdown]
# ## 2. Over 256 roads, against passive and Skyhook
#
# `simulate_metrics` runs the whole batch in one compiled program and returns the metrics per road, accumulated inside
# the rollout. The roads are ISO 8608 class C at 20 m/s, two independent tracks (left, right) with the rear wheels on the front
# wheels' track; the same roads for every controller (common random numbers), so the differences are the controllers'. The
# built-in Skyhook is the add-on form with the same sky-hook damping and force limit, so the hybrid differs from it by
# its groundhook term only. The native CPU kernel runs the built-in classes; a user's controller runs on the XLA engine
# (`m["engine"]`), with the same numbers to rounding.

# %%
keys = jax.random.split(jax.random.PRNGKey(0), N_ROADS)
q = jax.vmap(lambda k: js.road.iso8608(k, "C", speed=SPEED, duration=DURATION, dt=DT))(keys)   # (roads, T, 4)
CONTROLLERS = {"passive": js.controllers.passive(),
               "skyhook": js.controllers.make("skyhook", car, c_sky=2500.0, u_max=3000.0),
               "hybrid-hook": ctrl}
METRICS = {"heave_acc_wk_rms": "heave acc. Wk RMS [m/s^2]", "pitch_acc_we_rms": "pitch acc. We RMS [rad/s^2]",
           "roll_acc_we_rms": "roll acc. We RMS [rad/s^2]", "tyre_load_ratio": "dyn. tyre load / static [-]",
           "susp_defl_peak": "peak travel [m]", "force_rms": "force RMS [N]"}

def run(controller, roads=q):
    """The metrics over the roads, their means, and the engine that ran them."""
    m = js.simulate_metrics(car, controller, roads, dt=DT, warmup=WARMUP)
    return {k: float(np.mean(np.asarray(m[k]))) for k in METRICS}, m["engine"]

results = {}
for label, c in CONTROLLERS.items():
    t0 = time.perf_counter()
    results[label], engine = run(c)
    print(f"{label:12s} engine = {engine!r:9s} {N_ROADS} roads x {DURATION:g} s in {time.perf_counter() - t0:.1f} s")
table = [dict(metric=text, **{label: results[label][k] for label in results}) for k, text in METRICS.items()]
display(Markdown(markdown_table(table, ["metric"] + list(results), floatfmt=".4g")))

# %% [markdown]
# With its default gains the groundhook term costs comfort: it pushes on the body to hold the wheel, so the body
# feels the wheel hop. How much of it is worth having is a question of the loss, which section 3 differentiates and
# section 4 minimises.
#
# ## 3. Gradients with respect to the per-corner gains
#
# The rollout is a JAX program, so a loss built from its metrics is differentiable with respect to every leaf of the
# controller. Here: the weighted heave acceleration plus the tyre load ratio, each over the passive car's, on the first
# `N_GRAD` roads, differentiated with respect to both gain vectors at once (`jax.grad` of a function of a dict). One
# reverse-mode pass gives all eight derivatives; a central finite difference checks one of them.

# %%
qg = q[:N_GRAD]
ref, _ = run(CONTROLLERS["passive"], qg)

def loss(gains):
    """Comfort + road holding, each relative to the passive car (2 for the passive car)."""
    m = js.simulate_metrics(car, ctrl.replace(**gains), qg, dt=DT, warmup=WARMUP)
    return (jnp.mean(m["heave_acc_wk_rms"]) / ref["heave_acc_wk_rms"]
            + jnp.mean(m["tyre_load_ratio"]) / ref["tyre_load_ratio"])

gains = dict(c_sky=ctrl.c_sky, c_gnd=ctrl.c_gnd)
t0 = time.perf_counter()
value, grad = jax.value_and_grad(loss)(gains)
print(f"loss {float(value):.5f} on {N_GRAD} roads; value and gradient in {time.perf_counter() - t0:.1f} s (compilation included)")
display(Markdown(markdown_table(
    [dict(corner=c, sky=float(grad["c_sky"][i]) * 1e3, gnd=float(grad["c_gnd"][i]) * 1e3) for i, c in enumerate(CORNERS)],
    {"corner": "corner", "sky": "d loss / d c_sky [per kN s/m]", "gnd": "d loss / d c_gnd [per kN s/m]"}, floatfmt=".4g")))
h = 0.1                                         # N s/m (float64: a small step)
e = jnp.zeros(4).at[0].set(h)
fd = (loss(dict(gains, c_gnd=gains["c_gnd"] + e)) - loss(dict(gains, c_gnd=gains["c_gnd"] - e))) / (2 * h)
print(f"d loss / d c_gnd[FL]: gradient {float(grad['c_gnd'][0]):.6e}, central difference {float(fd):.6e}")

# %% [markdown]
# A positive derivative says that more of that gain raises this loss. The front and rear corners differ (the axles
# carry different shares of the body, and pitch couples them); left and right are close but, on a finite set of roads,
# not equal. The tuning loss of the next section is another function (it counts pitch and roll too, and the tyre load
# only beyond its bound), so its gradient can point elsewhere.
#
# ## 4. Tuning it: `jaxsusp tune`
#
# The recipe `hybrid_hook_tune.toml` next to the module names the factory by its import path; the recipe's
# `[controller]` table is the factory's options, and `parameters` names the leaves to tune by their field names (a
# nested leaf would be `"model.c1"`). The loss is the tuning loss of `docs/tuning.md`: the three ISO-weighted comfort
# terms, each over the passive car's, plus penalties for the tyre load beyond 1/3 of the static load and for the
# travel beyond 80 mm. The command is run below as it is on the command line, from the notebook's folder.

# %%
print(open(os.path.join(HERE, "hybrid_hook_tune.toml"), encoding="utf-8").read())
recipe = recipe_at_size("hybrid_hook_tune.toml", TUNE_SIZES)
tune_out = os.path.join(RUNS, "hybrid_hook_tune")
report = jaxsusp_command("tune", recipe, "--out", tune_out, "--quiet")
display(Markdown(report))
print("files:", sorted(os.listdir(tune_out)))
display(Image(filename=os.path.join(tune_out, "loss_curves.png")))

# %% [markdown]
# `tune.load_tuned(DIR)` rebuilds the tuned controller from the run's `tuned_parameters.json`: it records the kind
# (the import path), the factory's options and the recipe's folder, and builds the start controller again with
# `jaxsusp.controllers.make` before applying the tuned values. Below, the start and the tuned gains, and both
# controllers on the 256 roads of section 2 (not the roads they were tuned on).

# %%
vehicle, tuned = tune.load_tuned(tune_out)
print(type(tuned).__name__, "from", tuned.__module__)
display(Markdown(markdown_table(
    [dict(corner=c, sky0=float(ctrl.c_sky[i]), sky1=float(tuned.c_sky[i]), gnd0=float(ctrl.c_gnd[i]),
          gnd1=float(tuned.c_gnd[i])) for i, c in enumerate(CORNERS)],
    {"corner": "corner", "sky0": "c_sky start", "sky1": "c_sky tuned", "gnd0": "c_gnd start", "gnd1": "c_gnd tuned"},
    floatfmt=".4g")))
results["hybrid-hook, tuned"], engine = run(tuned)
cols = ["passive", "hybrid-hook", "hybrid-hook, tuned"]
display(Markdown(markdown_table([dict(metric=text, **{c: results[c][k] for c in cols}) for k, text in METRICS.items()],
                                ["metric"] + cols, floatfmt=".4g")))

# %% [markdown]
# In the default run the tuning trades groundhook for skyhook: the tyre load stays below the 1/3 bound, so its penalty
# is inactive and the loss asks for comfort alone, and the comfort terms gain from more sky-hook damping and lose from
# the groundhook term (section 3). With `tyre_bound = 0.25` in the recipe's `[loss]` table road holding binds from the
# start, and the same run answers per corner: the front corners still go to skyhook, while the rear ones keep and raise
# their groundhook and give up most of their sky-hook damping, which one pair of gains for the whole car could not do.
# At the small test sizes the numbers differ; the code paths are the same.

# %% [markdown]
# ## 5. In a sweep: `jaxsusp sweep`
#
# A sweep's `[[controller]]` table names the factory the same way; its other keys are the factory's options, and a
# list is a grid axis (here two groundhook gains, each one number for all four corners; four numbers would be a list
# of lists, `c_gnd = [[300.0, 300.0, 150.0, 150.0]]`). The configurations whose controllers share their structure run
# in one compiled program, and the module's source is part of the sweep's identity: edit it, and the sweep is another
# one. The results are `summary.csv` (mean and 95 % interval per grid point) and `results.csv` (one row per road).

# %%
print(open(os.path.join(HERE, "hybrid_hook_sweep.toml"), encoding="utf-8").read())
sweep_file = recipe_at_size("hybrid_hook_sweep.toml", SWEEP_SIZES)
sweep_out = os.path.join(RUNS, "hybrid_hook_sweep")
jaxsusp_command("sweep", sweep_file, "--out", sweep_out, "--quiet")
rows = sweep_plots.load_summary(sweep_out)
lines = sweep_plots.line_labels(rows)
display(Markdown(markdown_table(
    [dict(line=l, speed=r["speed"], n=r["n"], wk=r["heave_acc_wk_rms_mean"], lo=r["heave_acc_wk_rms_ci95_lo"],
          hi=r["heave_acc_wk_rms_ci95_hi"], tyre=r["tyre_load_ratio_mean"]) for l, r in zip(lines, rows)],
    {"line": "configuration", "speed": "speed [m/s]", "n": "roads", "wk": "heave Wk RMS [m/s^2]",
     "lo": "95 % CI low", "hi": "95 % CI high", "tyre": "tyre load ratio"}, floatfmt=".4g")))
show(sweep_plots.metric_vs_speed(rows, "heave_acc_wk_rms", title="ride comfort against speed"))
show(sweep_plots.metric_vs_speed(rows, "tyre_load_ratio", title="road holding against speed"))
print(f"notebook total: {time.perf_counter() - T_START:.0f} s; outputs in {RUNS}")

# %% [markdown]
# In the default run the picture of section 2 holds at every speed: the groundhook gains cost comfort, more of them
# more, and hold the wheels slightly better than the built-in Skyhook with the same sky-hook damping; the passive car's
# tyre load stays the lowest of all, since every active law here pushes on the wheels on top of the full passive damper.
#
# ## From here
#
# * Tune more: `jaxsusp tune hybrid_hook_tune.toml --out runs/hybrid_hook_tune` (more `steps` in the recipe resume the
#   run from its checkpoint); a sweep can name a finished run with `kind = "tuned"` and `run = "runs/..."`.
# * Give the controller state (`init(obs)` and a state returned by `update`), a design step (`prepare()`) or range
#   checks (`validate()`): the contract is on the docs page *Your own controller*.
# * `jaxsusp sweep FILE --out DIR` then `jaxsusp plot DIR` draws the standard figures of a sweep.
