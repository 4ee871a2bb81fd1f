"""The native kernel knows what it reads (jaxsusp.native.layout): perturbing any one leaf of the car or of a
built-in controller changes the native result exactly as it changes XLA's (float64, 1e-9 relative), and a
case with a field the kernel does not declare runs on XLA (``engine="native"`` names the field).

Each controller's perturbed cars run as one batch (car j has leaf j scaled), so the whole check is one
compiled program per controller and engine; the undeclared-field check runs PSMC's batch again (the
same programs)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp.native import layout
from native_cases import CAR, DT, NEEDS_KERNEL, roads

pytestmark = NEEDS_KERNEL

#: the built-in controllers with every optional leaf set (u_max too), so that every leaf is perturbed
#: (the passive law has no leaf of its own: the car's leaves, which the kernel reads in the same rows
#: for every law, are perturbed under each of the others, and the passive car's metrics are compared
#: with XLA's in test_native_calls)
PARITY_CASES = {
    "skyhook": lambda: js.controllers.skyhook(3500.0, u_max=900.0, model=CAR),
    "skyhook-ideal": lambda: js.controllers.skyhook(2500.0, ideal=True, u_max=2000.0, model=CAR),
    # the kernel reads LQR's gain (the design runs in JAX before either engine): perturb the gain itself
    "lqr": lambda: js.controllers.designed(js.controllers.lqr(CAR, u_max=1500.0)),
    "psmc": lambda: js.controllers.psmc(CAR, u_max=1200.0, groundhook=300.0),
}


def _perturbed_batch(car, controller):
    """``(names, cars, controllers)``: car 0 as given, car j with the j-th floating leaf of the car or
    of the controller scaled by 1.03, or, where it is 0 (the anti-roll bars of the article's car),
    set to 1000 (the batch axis leads every leaf)."""
    leaves = [("car" + jax.tree_util.keystr(p), ("car", i)) for i, (p, _) in
              enumerate(jax.tree_util.tree_leaves_with_path(car))]
    leaves += [("controller" + jax.tree_util.keystr(p), ("controller", i)) for i, (p, _) in
               enumerate(jax.tree_util.tree_leaves_with_path(controller))]
    n = len(leaves) + 1

    def stack(tree, which):
        flat, tdef = jax.tree_util.tree_flatten(tree)
        out = []
        for i, leaf in enumerate(flat):
            leaf = jnp.asarray(leaf)
            scale = jnp.ones((n,) + (1,) * leaf.ndim, leaf.dtype)
            for j, (_, (w, k)) in enumerate(leaves, start=1):
                if w == which and k == i:
                    scale = scale.at[j].set(1.03)
            wide = jnp.broadcast_to(leaf, (n,) + leaf.shape)
            out.append(jnp.where((wide == 0) & (scale != 1), 1000.0, wide * scale).astype(leaf.dtype))
        return jax.tree_util.tree_unflatten(tdef, out)

    return ["base"] + [name for name, _ in leaves], stack(car, "car"), stack(controller, "controller")


#: the statistics without the ISO weighting and band filters (every leaf acts on the accelerations
#: they filter, whatever filters them; they are compared with XLA's in test_native_calls and they
#: double the XLA program's compile)
KW = dict(warmup=0.05, travel_limit=0.02, force_limit=500.0, weighted=False, bands=())


@functools.lru_cache(maxsize=None)
def _case(kind):
    """``(names, cars, controllers, road)`` of a controller's perturbed batch, built once."""
    return (*_perturbed_batch(CAR, PARITY_CASES[kind]()), roads(1, 0.3, road_class="D")[0])


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(PARITY_CASES))
def test_every_leaf_of_the_car_and_the_controller_reaches_the_kernel(kind):
    names, cars, ctrls, q = _case(kind)
    xla = js.simulate_metrics(cars, ctrls, q, DT, engine="xla", **KW)
    nat = js.simulate_metrics(cars, ctrls, q, DT, engine="native", **KW)
    assert (xla["engine"], nat["engine"]) == ("xla", "native")
    for key in xla:
        a, b = np.asarray(xla[key], np.float64), np.asarray(nat[key], np.float64)
        scale = np.max(np.abs(a)) if a.size else 0.0
        for j, name in enumerate(names):
            np.testing.assert_allclose(b[j], a[j], rtol=1e-9, atol=1e-12 * scale, err_msg=f"{key}, {name} perturbed")
    # every car leaf is seen (the comparison is not vacuous for them); a controller leaf its law does
    # not use (Skyhook's model beyond the geometry and c1, say) changes neither engine
    moved = np.zeros(len(names), bool)
    for key in xla:
        a = np.asarray(xla[key], np.float64)
        moved |= np.abs(a - a[0]) > 1e-9 * np.maximum(np.abs(a[0]), 1e-30)
    unseen = [n for n, m in zip(names[1:], moved[1:]) if not m and n.startswith("car")]
    assert not unseen, f"perturbing these car leaves changed no metric: {unseen}"
    assert moved[1:].sum() >= len(jax.tree_util.tree_leaves(CAR)) + 1


@pytest.mark.slow
def test_a_field_the_kernel_does_not_declare_runs_on_xla_and_native_names_it(monkeypatch):
    # PSMC's perturbed batch of the parity test: its two programs, compiled there
    _, cars, psmc, q = _case("psmc")
    assert js.simulate_metrics(cars, psmc, q, DT, **KW)["engine"] == "native"
    # a car field the kernel forgot (as a new VehicleParams field would be): XLA, and native names it
    monkeypatch.setattr(layout, "CAR_FIELDS", layout.CAR_FIELDS - {"kn"})
    assert layout.unknown_field(cars, psmc) == "VehicleParams.kn"
    assert js.simulate_metrics(cars, psmc, q, DT, **KW)["engine"] == "xla"
    with pytest.raises(ValueError, match="VehicleParams.kn"):
        js.simulate_metrics(cars, psmc, q, DT, engine="native", **KW)
    monkeypatch.undo()
    # a controller field the kernel does not declare
    monkeypatch.setitem(layout.CONTROLLER_FIELDS, js.controllers.PSMC,
                        layout.CONTROLLER_FIELDS[js.controllers.PSMC] - {"groundhook"})
    assert layout.unknown_field(cars, psmc) == "PSMC.groundhook"
    with pytest.raises(ValueError, match="PSMC.groundhook"):
        js.simulate_metrics(cars, psmc, q, DT, engine="native", **KW)


def test_the_declarations_cover_exactly_the_built_in_classes_fields():
    # a field added to a built-in controller or to the car must be declared (or the class runs on XLA)
    assert {f.name for f in dataclasses.fields(js.VehicleParams)} == set(layout.CAR_FIELDS)
    for cls, known in layout.CONTROLLER_FIELDS.items():
        assert {f.name for f in dataclasses.fields(cls)} == set(known), cls.__name__
