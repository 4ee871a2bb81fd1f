"""The rollout's result: a car's (or a batch's) time histories, with shapes and units."""

from __future__ import annotations

from typing import Any

import jax

from .._tree import pytree_dataclass, static

__all__ = ["Trajectory"]


@pytree_dataclass
class Trajectory:
    """Time histories of a rollout; batch axes lead, then time, then the physical axis.

    ``x[..., k, :]`` is the state at ``t[k]``; ``u[..., k, :]`` the actuator force acting at ``t[k]``
    (held from ``t[k]`` over the control period by the ideal actuator; with a first-order actuator,
    ``VehicleParams.actuator_tau``, it follows ``command`` with that lag); accelerations are evaluated
    at the samples from the state, force and road at ``t[k]``.

    Shapes: ``...`` are the batch axes (none for one car), ``N`` the samples. Corners (the last
    axis of size 4) are in the order 1 front-left, 2 front-right, 3 rear-left, 4 rear-right (FL,
    FR, RL, RR); the body's three coordinates in the order heave, pitch, roll. Heights are
    positive up, positive pitch lowers the nose, positive roll raises the left side; all values
    are deviations from static equilibrium (:mod:`jaxsusp.model`).

    Fields:
      t: (N,) time [s], ``t[k] = k dt``.
      x: (..., N, 14) state in the order of article eq 9: heave z [m], pitch theta [rad], roll
        phi [rad], wheel heights zu1..zu4 [m], then their rates dz [m/s], dtheta, dphi [rad/s],
        dzu1..dzu4 [m/s].
      u: (..., N, 4) actuator forces U_1..U_4 [N] acting on the car at ``t[k]`` (FL, FR, RL, RR),
        positive pushing body and wheel apart.
      command: (..., N, 4) the controller's force commands [N], held from ``t[k]`` over the control
        period; equal to ``u`` for the ideal actuator (``actuator_tau = None``).
      q: (..., N, 4) road heights under the wheels q_1..q_4 [m] (FL, FR, RL, RR).
      body_accel: (..., N, 3) body accelerations: heave [m/s^2], pitch [rad/s^2], roll [rad/s^2].
      suspension_deflection: (..., N, 4) z_i - zu_i [m] (FL, FR, RL, RR), body corner height
        minus wheel height; positive = extension.
      suspension_velocity: (..., N, 4) dz_i - dzu_i [m/s] (FL, FR, RL, RR), the rate of
        ``suspension_deflection``; positive = extending.
      tyre_deflection: (..., N, 4) zu_i - q_i [m] (FL, FR, RL, RR); positive = the wheel above
        its static position on the road (the tyre's load below static by ``kt (zu_i - q_i)``).
      diverged: (...) bool, True where the car left the model's range at some sample: a state not
        finite or a suspension deflection beyond :data:`jaxsusp.metrics.DIVERGENCE_DEFLECTION`
        (the criterion of :func:`jaxsusp.simulate_metrics` and :func:`jaxsusp.metrics.summary`).
      diverged_step: (...) int32, the first such sample ``k`` (index into ``t``), -1 where none.
      controller_state: the controller's state after the last step (its own pytree).
      dt: integration step [s] (static).

    Its ``repr`` is one line (batch, samples, step, cars diverged); :meth:`to_dataframe` and
    :meth:`to_xarray` give the histories as pandas and xarray tables with named columns and units.
    """

    t: jax.Array                      #: (N,) time [s]
    x: jax.Array                      #: (..., N, 14) state, order of article eq 9 (z, theta, phi, zu1-4, rates)
    u: jax.Array                      #: (..., N, 4) actuator forces U_i [N] acting, corners FL, FR, RL, RR
    command: jax.Array                #: (..., N, 4) controller force commands [N], held over the period
    q: jax.Array                      #: (..., N, 4) road heights under the wheels [m], FL, FR, RL, RR
    body_accel: jax.Array             #: (..., N, 3) heave [m/s^2], pitch, roll [rad/s^2]
    suspension_deflection: jax.Array  #: (..., N, 4) z_i - zu_i [m] (positive = extension), FL, FR, RL, RR
    suspension_velocity: jax.Array    #: (..., N, 4) dz_i - dzu_i [m/s], FL, FR, RL, RR
    tyre_deflection: jax.Array        #: (..., N, 4) zu_i - q_i [m], FL, FR, RL, RR
    diverged: jax.Array               #: (...) bool: a state not finite or a deflection out of range
    diverged_step: jax.Array          #: (...) int32: the first such sample, -1 where none
    controller_state: Any             #: the controller's state after the last step
    dt: float = static(doc="integration step [s]")

    @property
    def fs(self) -> float:
        """Sample rate [Hz]."""
        return 1.0 / self.dt

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The batch axes ``...`` (``()`` for one car)."""
        return tuple(self.x.shape[:-2])

    def __repr__(self):
        from ..tables import trajectory_repr

        return trajectory_repr(self)

    def _repr_html_(self):
        from ..tables import trajectory_html

        return trajectory_html(self)

    def to_dataframe(self):
        """The time histories as a ``pandas.DataFrame``: index ``time`` [s], one column per signal.

        Columns ``z, theta, phi, zu_fl .. zu_rr``, the rates ``dz .. dzu_rr``, ``u_fl ..``,
        ``command_fl ..``, ``q_fl ..``, ``heave_acc, pitch_acc, roll_acc``, ``susp_defl_fl ..``,
        ``susp_vel_fl ..``, ``tyre_defl_fl ..`` (:data:`jaxsusp.tables.TRAJECTORY_COLUMNS`); a batch
        in long form with a leading ``car`` column (the flat index over the batch axes).

        Returns:
          The frame of :func:`jaxsusp.tables.trajectory_frame` (``attrs["units"]``: every column's unit).
        """
        from ..tables import trajectory_frame

        return trajectory_frame(self)

    def to_xarray(self):
        """The time histories as an ``xarray.Dataset``: dimensions ``car`` and ``time``, units as attributes.

        Returns:
          The dataset of :func:`jaxsusp.tables.trajectory_dataset`.

        Raises:
          ModuleNotFoundError: xarray is not installed.
        """
        from ..tables import trajectory_dataset

        return trajectory_dataset(self)
