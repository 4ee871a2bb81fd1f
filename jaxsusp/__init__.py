"""jaxsusp: a differentiable batch simulator for vehicle active suspension, in JAX.

The public API::

    import jaxsusp as js
    car = js.VehicleParams.paper()
    q = js.road.iso8608(key, "C", speed=20.0, duration=20.0, dt=1e-3)
    traj = js.simulate(car, js.controllers.skyhook(3000.0), q, dt=1e-3)
"""

from . import analysis, controllers, metrics, model, road, streaming
from .analysis import closed_loop_poles
from .model import CarState, dynamics, linearize, modal_frequencies
from .params import VehicleParams
from .simulate import Trajectory, simulate, simulate_metrics

__version__ = "0.1.0"

__all__ = ["VehicleParams", "CarState", "Trajectory", "dynamics", "linearize", "modal_frequencies",
           "simulate", "simulate_metrics", "closed_loop_poles", "analysis", "controllers", "metrics", "model",
           "road", "__version__"]
