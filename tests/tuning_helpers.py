"""Shared by the tuning tests: small problems, problems without a compiled passive reference, recipes
written to a temporary folder, checkpoints without a rollout, a validation loss that rises, and steps
that move the parameters without a rollout."""

import os

import jax
import jax.numpy as jnp
import pytest

from jaxsusp import tune
from jaxsusp.params import VehicleParams

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: a two-parameter Skyhook recipe on short roads (the line numbers of its keys are part of the tests)
BASE = ("[tune]\nname = 'tiny'\nfamily = 'skyhook'\nparameters = ['c_sky', 'vehicle.c1']\nsteps = 1\n"
        "mode = 'reverse'\n[controller]\nc_sky = 3000.0\nideal = false\nu_max = 3000.0\n[roads]\n"
        "speeds = [20.0]\nduration = 1.0\nwarmup = 0.2\nbatch = 4\nvalidation = 4\ncheckpoint_every = 100\n")

#: the Skyhook start these tests tune from, stated (make's Skyhook is the add-on form, unlimited)
SKYHOOK_START = dict(ideal=True, u_max=3000.0)

#: a one-parameter Skyhook recipe of two steps on two half-second roads (the ideal form at 3 kN)
RECIPE = ("[tune]\nname = 'tiny'\nfamily = 'skyhook'\nparameters = ['c_sky']\nsteps = 2\nmode = 'reverse'\n"
          "[roads]\nspeeds = [20.0]\nduration = 0.5\nwarmup = 0.1\nbatch = 2\nvalidation = 2\n"
          "checkpoint_every = 100\n[controller]\nideal = true\nu_max = 3000.0\n")


def write_recipe(tmp_path, text=RECIPE, name="r.toml"):
    """``text`` written as ``tmp_path/name``; its path."""
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def start(family, car=None):
    """The start controller of the tests' problems: :data:`SKYHOOK_START` for Skyhook, else make's."""
    return tune.start_controller(family, car, **(SKYHOOK_START if family == "skyhook" else {}))


def small(family, names, **kw):
    """A small :func:`~jaxsusp.tune.make_problem` problem (two speeds, 3 s roads) with ``kw`` on top."""
    base = dict(duration=3.0, warmup=1.0, batch=8, n_val=8, speeds=(15.0, 25.0), checkpoint_every=100)
    base.update(kw)
    if "controller" not in base:
        base["controller"] = start(family, base.get("vehicle"))
    return tune.make_problem(family, names, **base)


def fake(family, names, **kw):
    """A TuningProblem without make_problem's compiled passive reference (unit reference)."""
    car = kw.pop("vehicle", None) or VehicleParams.paper()
    ctrl = kw.pop("controller", None) or start(family, car)
    base = dict(duration=1.0, warmup=0.2, batch=2, n_val=2, speeds=(20.0,), checkpoint_every=100)
    base.update(kw)
    ref = {a: {s: 1.0 for s in base["speeds"]} for a in ("heave", "pitch", "roll")}
    return tune.TuningProblem(family=family, names=tuple(names), base_vehicle=car, base_controller=ctrl,
                              weights=tune.LossWeights(), reference=ref, **base)


def fake_skyhook(names=("c_sky",), **kw):
    """A skyhook TuningProblem without make_problem's compiled passive reference (unit reference)."""
    car = VehicleParams.paper()
    base = dict(duration=0.5, warmup=0.1, batch=2, n_val=2, speeds=(20.0,), checkpoint_every=100)
    base.update(kw)
    ref = {a: {s: 1.0 for s in base["speeds"]} for a in ("heave", "pitch", "roll")}
    return tune.TuningProblem(family="skyhook", names=tuple(names), base_vehicle=car,
                              base_controller=start("skyhook", car), weights=tune.LossWeights(),
                              reference=ref, **base)


def stepped(tuner, state, n):
    """``state`` after ``n`` optimiser updates with zero gradients and their history rows: a
    checkpoint whose step agrees with its history and optimiser state, without a rollout."""
    opt_state, raw = state["opt_state"], state["raw"]
    for _ in range(n):
        _, opt_state = tuner.opt.update(jax.tree_util.tree_map(jnp.zeros_like, raw), opt_state, raw)
    return dict(state, step=n, opt_state=opt_state,
                history=[dict(step=i + 1, train=1.0) for i in range(n)])


@pytest.fixture
def rising(monkeypatch):
    """Tuner steps that leave the parameters as they are and a validation loss that rises at every
    evaluation (no rollout is compiled)."""
    calls = []

    def step(self, state, mode):
        raw = state["raw"]
        _, opt_state = self.opt.update(jax.tree_util.tree_map(jnp.zeros_like, raw), state["opt_state"], raw)
        return dict(state, step=state["step"] + 1, opt_state=opt_state), 1.0

    def validation(self, raw):
        calls.append(1)
        return float(len(calls)), {}

    monkeypatch.setattr(tune.Tuner, "step", step)
    monkeypatch.setattr(tune.Tuner, "validation", validation)
    return calls


@pytest.fixture
def drifting(monkeypatch):
    """Tuner steps that move every raw variable by 0.1 (the optimiser's state counting them) and a
    validation loss that falls as they move: a run whose parameters change, without a rollout."""

    def step(self, state, mode):
        raw = state["raw"]
        _, opt_state = self.opt.update(jax.tree_util.tree_map(jnp.zeros_like, raw), state["opt_state"], raw)
        moved = {n: v + 0.1 for n, v in raw.items()}
        return dict(state, step=state["step"] + 1, raw=moved, opt_state=opt_state), 2.0 + 0.25 * state["step"]

    def validation(self, raw):
        return 1.0 / (1.0 + float(sum(jnp.sum(v) for v in raw.values()))), {}

    monkeypatch.setattr(tune.Tuner, "step", step)
    monkeypatch.setattr(tune.Tuner, "validation", validation)
