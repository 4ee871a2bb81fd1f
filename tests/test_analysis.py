"""closed_loop_poles: the engine's loop linearised about rest, against continuous-time eigenvalues
computed independently from the linear model, and what it says about the article's PSMC."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp.controllers.lqr import lqr_gain
from errors import raises_naming

CAR = js.VehicleParams.paper()
LIN = CAR.linear()


def _match(s_discrete, s_continuous, rtol):
    """Every continuous eigenvalue has a discrete pole within rtol |s| (+ a small absolute slack)."""
    for sc in s_continuous:
        err = np.min(np.abs(s_discrete - sc))
        assert err <= rtol * abs(sc) + 1e-6, (sc, err)


@pytest.mark.slow
def test_passive_poles_are_the_linear_model_eigenvalues():
    """With anti-roll bars (front and rear different): the loop's poles come from the rollout, the
    eigenvalues from linearize, two paths the bars must both reach."""
    lin = LIN.replace(arb_front=jnp.asarray(20000.0), arb_rear=jnp.asarray(8000.0))
    A, _, _ = js.linearize(lin)
    poles = js.closed_loop_poles(lin, js.controllers.passive(), 1e-3)
    assert len(poles.s) == 14 and not np.any(poles.unstable())
    # RK4 at 1 ms maps exp(A dt) to fifth order in omega dt: 1e-5 of |s| for the 12 Hz wheel hop
    _match(poles.s, np.linalg.eigvals(np.asarray(A)), rtol=1e-5)
    assert np.all(np.diff(poles.damping) >= 0)                   # least damped first
    # five steps per control period: the same poles (lambda^5 per period, the same s)
    slow = js.closed_loop_poles(lin, js.controllers.passive(), 1e-3, control_dt=5e-3)
    assert slow.control_dt == pytest.approx(5e-3)
    _match(slow.s, poles.s, rtol=1e-9)


@pytest.mark.slow
def test_lqr_poles_approach_the_continuous_closed_loop():
    """u = -K_x x on a flat road (the road-model states are zero): the continuous poles of A - B K_x;
    at a 0.1 ms control period the sampled loop is within 1 % of them."""
    A, B, _ = (np.asarray(m) for m in js.linearize(LIN))
    ctl = js.controllers.lqr(CAR)
    K = np.asarray(lqr_gain(LIN, ctl.w_acc, ctl.w_defl, ctl.w_tyre, ctl.w_force, ctl.travel, ctl.force_scale,
                            ctl.speed, ctl.f0))
    poles = js.closed_loop_poles(LIN, ctl, 1e-4)
    _match(poles.s, np.linalg.eigvals(A - B @ K[:, :14]), rtol=1e-2)


@pytest.mark.slow
def test_lagging_actuator_poles_include_the_actuator_and_the_controllers_force_state():
    """22-state LQR on 10 ms actuators: the loop [x, U] with U_c = -K_x x - K_U U, dU/dt = (U_c - U)/tau
    (continuous, assembled here); the analysed loop also carries the controller's copy of U, which
    tracks the plant's exactly (its own poles, the lag's exp(-T_c/tau), are exact). At a 20 us
    control period the sampled loop is within 1 % of the continuous one."""
    tau = 0.01
    car = CAR.replace(actuator_tau=jnp.asarray(tau))
    A, B, _ = (np.asarray(m) for m in js.linearize(LIN))
    ctl = js.controllers.lqr(car)
    K = np.asarray(lqr_gain(car.linear(), ctl.w_acc, ctl.w_defl, ctl.w_tyre, ctl.w_force, ctl.travel,
                            ctl.force_scale, ctl.speed, ctl.f0))
    Kx, Ku = K[:, :14], K[:, 18:]
    M = np.block([[A, B], [-Kx / tau, -(np.eye(4) + Ku) / tau]])
    poles = js.closed_loop_poles(car.linear(), ctl, 2e-5)      # the loop has a 73 Hz real pole
    assert len(poles.s) == 14 + 4 + 4
    _match(poles.s, np.linalg.eigvals(M), rtol=1e-2)
    _match(poles.s, np.full(4, -1.0 / tau), rtol=1e-6)
    assert not np.any(poles.unstable())


@pytest.mark.slow
def test_the_articles_psmc_undamps_wheel_hop_and_groundhook_restores_it():
    """On the linear car the article's law cancels the suspension's damping of the wheels: the three
    wheel-hop pairs near 12 Hz are *unstable* at 1 kHz (measured zeta = -0.0035; the car's unmodelled
    nonlinear damper is what bounds them on the nonlinear car), a 3 ms actuator lag makes them grow
    6x faster (-0.023), and the groundhook term (c_g = 1500 N s/m) damps them (+0.12)."""
    def hop(poles):
        sel = (poles.frequency > 9.0) & (poles.frequency < 14.0)
        return poles.damping[sel].min()

    article = js.closed_loop_poles(LIN, js.controllers.psmc(CAR), 1e-3)
    assert np.sum(article.unstable()) == 6 and -0.01 < hop(article) < 0
    unstable = article.frequency[article.unstable()]
    assert np.all((unstable > 11.0) & (unstable < 13.0)), unstable
    lagged = CAR.replace(actuator_tau=jnp.asarray(0.003))
    slow = js.closed_loop_poles(lagged.linear(), js.controllers.psmc(lagged, model_actuator_tau=0.0), 1e-3)
    assert hop(slow) < 4 * hop(article)
    damped = js.closed_loop_poles(LIN, js.controllers.psmc(CAR, groundhook=1500.0), 1e-3)
    assert not np.any(damped.unstable()) and hop(damped) > 0.1
    assert "frequency [Hz]" in damped.table(3, 0.5)


def test_batched_input_is_refused():
    with raises_naming(ValueError, "closed_loop_poles", "params", "(2,)"):
        js.closed_loop_poles(LIN.replace(m=jnp.array([1000.0, 1200.0])), js.controllers.passive(), 1e-3)
