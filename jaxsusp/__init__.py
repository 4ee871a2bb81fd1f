"""jaxsusp: a differentiable batch simulator for vehicle active suspension, in JAX.

The public API::

    import jaxsusp as js
    car = js.VehicleParams.paper()
    q = js.road.iso8608(key, "C", speed=20.0, duration=20.0, dt=1e-3)
    traj = js.simulate(car, js.controllers.skyhook(3000.0), q, dt=1e-3)
    frame = traj.to_dataframe()                      # pandas: time index, named columns, units in attrs
    tables = js.load_sweep("runs/smoke")             # a finished sweep's results, summary, diverged

Importing the package imports nothing else: every name here, and every submodule as an attribute
(``js.road``), is imported on first use (PEP 562), so the command line answers ``--help`` without
importing JAX.
"""

import importlib as _importlib
import sys as _sys
import types as _types

__version__ = "0.1.0"

#: public names -> the submodule that defines them
_NAMES = {"closed_loop_poles": "analysis", "CarState": "model", "dynamics": "model", "linearize": "model",
          "modal_frequencies": "model", "VehicleParams": "params", "Trajectory": "simulate",
          "simulate": "simulate", "simulate_metrics": "simulate", "load_sweep": "tables", "load_tune": "tables"}

__all__ = ["VehicleParams", "CarState", "Trajectory", "dynamics", "linearize", "modal_frequencies",
           "simulate", "simulate_metrics", "closed_loop_poles", "load_sweep", "load_tune", "analysis", "controllers",
           "metrics", "model", "road", "tables", "__version__"]


def __getattr__(name):
    if not name.startswith("_"):
        # the integrator registers VehicleParams.validate's step check (params sits below it); not for
        # a private submodule, which `from . import _x` inside the package asks for while importing
        _importlib.import_module(".integrate", __name__)
    if name in _NAMES:
        value = getattr(_importlib.import_module(f".{_NAMES[name]}", __name__), name)
        setattr(_sys.modules[__name__], name, value)
        return value
    if not name.startswith("__"):      # a submodule as an attribute, imported now
        try:
            return _importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted({n for n in globals() if not n.startswith("_")} | set(__all__))


class _Package(_types.ModuleType):
    """The package's module type: ``jaxsusp.simulate`` stays the function when the submodule of the
    same name is imported (the import system then sets the package's attribute to the module)."""

    def __setattr__(self, name, value):
        if isinstance(value, _types.ModuleType) and _NAMES.get(name) == name:
            value = getattr(value, name)
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package
