"""Settings of the article's comparison (:func:`jaxsusp.reproduce.reproduce`), importable without JAX
so that ``jaxsusp reproduce --help`` shows their defaults at once."""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

__all__ = ["ReproduceConfig"]

#: rollouts of every road: the controllers compared, and those run again with the tyre free to lift off
_N_CONTROLLERS, _N_LIFTOFF = 5, 3


@dataclasses.dataclass(frozen=True)
class ReproduceConfig:
    """Settings of :func:`jaxsusp.reproduce.reproduce` (defaults need no change to reproduce the
    article); also ``jaxsusp.reproduce.ReproduceConfig``."""

    n_roads: int = 200            #: road realisations (one batched call per controller)
    road_class: Any = "C"         #: ISO 8608 class or Gd(n0) [m^3]
    speed: float = 20.0           #: [m/s]
    duration: float = 20.0        #: [s]
    warmup: float = 2.0           #: dropped from every statistic [s]
    dt: float = 1e-3              #: integration step [s]
    layout: str = "delayed"       #: wheel layout of the road
    seed: int = 0                 #: PRNG seed of the roads
    c_sky: float = 5000.0         #: ideal Skyhook gain [N s/m] (the note's "article level")
    u_max: float = 3000.0         #: actuator force limit of every active controller [N]
    travel_limit: float = 0.08    #: suspension travel limit [m] (reported, not enforced)
    roadholding_R: float = 6.0    #: R / T^2 of the road-holding PSMC (tyre load under 1/3)
    n_psd: int = 16               #: realisations recorded in full for the PSDs
    n_tradeoff: int = 32          #: realisations for the R trade-off curve
    actuator_tau: float | None = None  #: first-order actuator lag [s] (VehicleParams.actuator_tau); None: ideal
    tradeoff_R: tuple = (1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0)  #: R / T^2 values

    def validate(self):
        """Check every setting (ranges, the time grid, the car at this step) before anything runs.

        Returns:
            ``self``.

        Raises:
            ValueError: naming the setting (:class:`jaxsusp.limits.LimitError` for a ``dt`` below
                :data:`jaxsusp.limits.DT_MIN` or a speed outside the allowed range).
        """
        from . import limits, road
        from .integrate import time_grid_problem

        if isinstance(self.n_roads, bool) or not isinstance(self.n_roads, numbers.Integral) or self.n_roads < 2:
            raise ValueError(f"n_roads = {self.n_roads!r} must be an integer >= 2 (intervals need realisations)")
        for name in ("speed", "duration", "dt", "c_sky", "u_max", "travel_limit"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} = {v!r} must be a positive number")
        limits.check_dt(self.dt, "dt")
        limits.check_speed(self.speed, "speed")
        problem = time_grid_problem(self.duration, self.dt, self.warmup)
        if problem:
            raise ValueError(f"{problem[0]} = {problem[1]}")
        if not 1 <= self.n_psd <= self.n_roads or not 1 <= self.n_tradeoff <= self.n_roads:
            raise ValueError(f"n_psd and n_tradeoff must be between 1 and n_roads = {self.n_roads}")
        road.gd_n0(self.road_class)
        tau = self.actuator_tau
        if tau is not None and not (isinstance(tau, (int, float)) and math.isfinite(tau) and tau >= 0):
            raise ValueError(f"actuator_tau = {tau!r} must be None or a finite number of seconds >= 0")
        self.vehicle().validate(self.dt)    # the car at this step, its actuator lag included
        return self

    def check_size(self, *, allow_long: bool = False, names: tuple[str, str] = ("n_roads", "duration")):
        """Refuse a comparison too long or too large, before anything is drawn or compiled.

        Refused: work beyond :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps (without
        ``allow_long``), or roads and trajectories that would not fit the machine's memory.

        Args:
            allow_long: accept any amount of work (the memory check stays).
            names: how the message names ``n_roads`` and ``duration`` (the CLI's ``--n-roads``).

        Returns:
            ``self`` (a validated config).

        Raises:
            jaxsusp.limits.LimitError: naming ``names[0]``, the estimate and the remedy.
        """
        import jax.numpy as jnp

        from . import limits, road
        from .simulate import simulate_nbytes

        n_steps = self.duration / self.dt
        n_samples = n_steps + 1
        rollouts = ((_N_CONTROLLERS + _N_LIFTOFF) * self.n_roads + _N_CONTROLLERS * self.n_psd
                    + len(self.tradeoff_R) * self.n_tradeoff)
        limits.check_work(rollouts * n_steps, names[0], allow_long=allow_long)
        dtype = jnp.result_type(float)
        itemsize = jnp.dtype(dtype).itemsize
        roads = self.n_roads * n_samples * 4 * itemsize
        # drawing the roads, then, with them held, the largest of: the histories of n_psd roads, the
        # trade-off's road for every R (batch-last), the XLA engine's batch-last copy of the roads
        peak = max(road.iso8608_nbytes(n_samples, dtype, cars=self.n_roads),
                   roads + max(simulate_nbytes(self.n_psd, n_samples, dtype, self.actuator_tau is not None),
                               len(self.tradeoff_R) * self.n_tradeoff * n_samples * 4 * itemsize, roads))
        limits.check_memory(peak, f"{self.n_roads} roads of {n_samples:.0f} samples and their rollouts", names[0],
                            advice=f"reduce {names[0]} or {names[1]}")
        return self

    def vehicle(self):
        """The article's car (Table 1), with this configuration's actuator lag.

        Returns:
            The car (:meth:`jaxsusp.VehicleParams.paper`, ``actuator_tau`` set where given).
        """
        import jax.numpy as jnp

        from .params import VehicleParams

        car = VehicleParams.paper()
        return car if self.actuator_tau is None else car.replace(actuator_tau=jnp.asarray(float(self.actuator_tau)))
