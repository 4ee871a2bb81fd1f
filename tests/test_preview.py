"""Road preview in the observation (jaxsusp.engine.preview): the previewed heights are the road the wheels
meet later, on array roads and road streams, as far as the preview's sources reach; measurement noise drawn
from the road's keys; the checks; the native kernel's refusal; a stream's program independent of the
duration; controllers without preview unchanged."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from errors import raises_naming
from jaxsusp._tree import event_ndims, to_batch_last
from jaxsusp.controllers import Controller, Preview, static
from jaxsusp.engine.preview import chunk_noise
from jaxsusp.engine.scan import rollout
from jaxsusp.engine.select import native_engine

CAR = js.VehicleParams.paper()
DT, SPEED = 1e-3, 20.0
#: a 0.3 m sensor sees 15 samples ahead at 20 m/s; the rear wheels, 155 samples behind, all 30
PREVIEW = Preview(samples=30, wheelbase=True, lookahead=0.3)
FRONT_REACH = 15


class Recorder(Controller):
    """No force; its state records every previewed window, and the window ``init`` saw."""

    preview: Preview = static(PREVIEW)
    periods: int = static(240)
    name = "recorder"

    def init(self, obs):
        B = obs.x.wheel.shape[-1]
        return (jnp.zeros((B,), jnp.int32), jnp.zeros((self.periods + 1, self.preview.samples, 4, B)), obs.preview)

    def update(self, state, obs):
        i, seen, first = state
        return jnp.zeros_like(obs.x.wheel), (i + 1, jax.lax.dynamic_update_index_in_dim(seen, obs.preview, i[0], 0),
                                             first)


class Sees(Controller):
    """A stateless controller that reads its preview (for the program-size test)."""

    preview: Preview = static(PREVIEW)
    name = "sees"

    def update(self, state, obs):
        return -1e3 * jnp.sum(obs.preview, axis=0), state


@pytest.fixture(scope="module")
def keys():
    return jax.random.split(jax.random.PRNGKey(3), 2)


def _arrays(keys, layout, duration=0.3):
    return np.stack([np.asarray(js.road.iso8608(k, "C", SPEED, duration, DT, layout=layout)) for k in keys])


def _expected_known(preview, n_sub=1):
    """(H, 4) entries the sources reach at 20 m/s for the article's car (155 samples of rear delay)."""
    j = np.arange(1, preview.samples + 1)[:, None] * n_sub
    front = j <= preview.lookahead / (SPEED * DT) + 1e-9
    rear = (j <= 155 + preview.lookahead / (SPEED * DT) + 1e-9) & preview.wheelbase
    return np.concatenate([front, front, rear, rear], axis=1)


def _check_windows(seen, road, known, n_sub, periods):
    """Every window equals the road ``j`` periods later where known, 0 elsewhere; (B, periods, H, 4)."""
    H = seen.shape[2]
    for k in range(periods - H):
        ahead = road[:, (k + np.arange(1, H + 1)) * n_sub]            # (B, H, 4): samples (k + j) n_sub
        np.testing.assert_array_equal(seen[:, k], np.where(known, ahead, 0.0))


@pytest.mark.slow
@pytest.mark.parametrize("n_sub", [1, 2])
def test_on_an_array_road_the_preview_is_the_road_ahead(keys, n_sub):
    q = _arrays(keys, "delayed")                                      # (2, 301, 4)
    periods = 300 // n_sub
    traj = js.simulate(CAR, Recorder(periods=periods), q, DT, control_dt=n_sub * DT, speed=SPEED)
    _, seen, first = (np.asarray(a) for a in traj.controller_state)
    known = _expected_known(PREVIEW, n_sub)
    assert known[:, 0].sum() == FRONT_REACH // n_sub and known[:, 2].all()
    _check_windows(seen, q, known, n_sub, periods)
    np.testing.assert_array_equal(first, seen[:, 0])                  # init sees the first window too
    assert np.all(seen[:, 160 // n_sub:(300 - 30 * n_sub) // n_sub, :, 2:] != 0)  # the rear wheels' rough road


def _stream_run(keys, layout, preview, chunk):
    """The previewed windows (B, periods + 1, H, 4) and the road driven on (B, T, 4) of a 0.3 s stream."""
    stream = js.road.iso8608_stream(keys, "C", SPEED, 0.3, DT, layout=layout)
    B, ctrl = len(keys), Recorder(preview=preview, periods=300)
    c_bl, p_bl = to_batch_last(ctrl, event_ndims(ctrl), (B,)), to_batch_last(CAR, event_ndims(CAR), (B,))
    _, _, (_, seen, _), _, q = rollout(p_bl, c_bl, stream, DT, js.model.CarState.zeros((B,), jnp.float64),
                                       chunk_steps=chunk, observe=lambda s: s.q)
    return np.moveaxis(np.asarray(seen), -1, 0), np.moveaxis(np.asarray(q), -1, 0)


@pytest.mark.slow
@pytest.mark.parametrize("layout, preview", [("delayed", PREVIEW),
                                             ("independent", Preview(samples=30, lookahead=0.3))])
def test_a_road_stream_previews_the_road_it_draws(keys, layout, preview):
    seen, q = _stream_run(keys, layout, preview, None if layout == "delayed" else 64)
    _check_windows(seen, q, _expected_known(preview), 1, 300)          # what the wheels meet later, bitwise
    np.testing.assert_allclose(q, _arrays(keys, layout), rtol=0, atol=1e-12)   # iso8608's road
    if layout == "independent":
        return
    # measurement noise: readings of the same road, their errors drawn per wheel and road sample from the
    # road's key, whatever the chunks and the batch (one car alone, 64-step chunks)
    noisy = Preview(samples=30, wheelbase=True, lookahead=0.3, noise=0.01)
    read, q1 = _stream_run(keys[:1], layout, noisy, 64)
    np.testing.assert_allclose(q1, q[:1], rtol=0, atol=1e-15)
    normals = np.asarray(chunk_noise(jnp.asarray(js.road.iso8608_stream(keys[:1], "C", SPEED, 0.3, DT).keys), 0,
                                     301, jnp.float64))[:, :, 0]       # (T, 4): wheel i's error at sample n
    known = _expected_known(noisy)
    for k in range(270):
        ahead = q1[0, k + 1:k + 31] + 0.01 * normals[k + 1:k + 31]
        np.testing.assert_allclose(read[0, k], np.where(known, ahead, 0.0), rtol=0, atol=1e-15)
    errors = (read[0, :270][:, known] - seen[0, :270][:, known]).ravel()
    assert 0.009 < np.std(errors) < 0.011 and abs(np.mean(errors)) < 1e-3


def test_the_checks_name_what_a_preview_needs(keys):
    q = _arrays(keys, "delayed", 0.05)
    independent = js.road.iso8608_stream(keys, "C", SPEED, 0.05, DT, layout="independent")
    with raises_naming(ValueError, "wheelbase", "independent"):
        js.simulate_metrics(CAR, Recorder(), independent, DT)
    with raises_naming(ValueError, "speed"):
        js.simulate(CAR, Recorder(), q, DT)
    with raises_naming(ValueError, "speed"):
        js.simulate(CAR, Recorder(), q, DT, speed=-1.0)
    with raises_naming(ValueError, "preview_key"):
        js.simulate_metrics(CAR, Recorder(preview=Preview(samples=5, lookahead=1.0, noise=0.01)), q, DT,
                            speed=SPEED)
    with raises_naming(ValueError, "speed"):
        js.simulate_metrics(CAR, Recorder(), independent, DT, speed=SPEED)   # a stream has its own
    for bad, name in ((dict(samples=0, lookahead=1.0), "samples"), (dict(samples=3, lookahead=-1.0), "lookahead"),
                      (dict(samples=3, lookahead=1.0, noise=float("nan")), "noise"), (dict(samples=3), "lookahead")):
        with raises_naming(ValueError, name):
            Preview(**bad)
    with raises_naming(TypeError, "wheelbase"):
        Preview(samples=3, wheelbase="yes")


def test_the_native_kernel_refuses_a_preview_by_name(keys):
    q = jnp.asarray(_arrays(keys, "delayed", 0.05))
    with raises_naming(ValueError, "Recorder.preview"):
        native_engine("native", CAR, Recorder(), jnp.float64, q)
    wrapped = js.controllers.designed(Recorder())
    assert wrapped.preview == PREVIEW and "Recorder.preview" in js.native.unsupported(CAR, wrapped, jnp.float64, q)
    assert js.native.unsupported(CAR, js.controllers.preview_lqr(CAR), jnp.float64, q).count("preview") >= 1


def _shapes(jaxpr, out):
    """Every variable's shape in ``jaxpr`` and the jaxprs inside it, and each scan's length."""
    for eqn in jaxpr.eqns:
        out.extend(tuple(v.aval.shape) for v in eqn.outvars)
        for p in eqn.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    _shapes(inner, out)
    return out


def test_a_previewing_stream_rollout_is_the_same_program_for_any_duration(keys):
    ctrl = to_batch_last(Sees(), event_ndims(Sees()), (2,))
    p_bl = to_batch_last(CAR, event_ndims(CAR), (2,))
    programs = []
    for duration in (0.5, 2.0):
        stream = js.road.iso8608_stream(keys, "C", SPEED, duration, DT)
        run = lambda s: rollout(p_bl, ctrl, s, DT, js.model.CarState.zeros((2,), jnp.float64),  # noqa: E731
                                chunk_steps=100, accumulate=(lambda s0: jnp.zeros(()),
                                                             lambda a, s: a + jnp.sum(s.x.body ** 2)))[3]
        chunks = int(round(duration / DT)) // 100
        # every array but the chunks' own index and last road sample, which the engine stacks per chunk
        programs.append(sorted(s for s in _shapes(jax.make_jaxpr(run)(stream).jaxpr, []) if s[:1] != (chunks,)))
    assert programs[0] == programs[1]          # the carry and every array in it: only the scan's length differs


def test_without_preview_the_observation_and_the_result_are_unchanged(keys):
    class Looks(Controller):
        c_sky: jax.Array = js.controllers.param(shape=())
        name = "looks"

        def update(self, state, obs):
            assert obs.preview is None and Controller.preview is None
            return -self.c_sky * obs.x.body_rate[:1] * jnp.ones((4, 1)), state

    q = _arrays(keys, "delayed", 0.05)
    ctrl = Looks(c_sky=jnp.asarray(2000.0))
    plain = js.simulate_metrics(CAR, ctrl, q, DT, weighted=False, bands=())
    given = js.simulate_metrics(CAR, ctrl, q, DT, weighted=False, bands=(), speed=SPEED,
                                preview_key=jax.random.PRNGKey(0))
    for k in plain:
        np.testing.assert_array_equal(plain[k], given[k])


@pytest.mark.slow
def test_poles_and_continued_runs_take_a_previewing_controller(keys):
    poles = js.closed_loop_poles(CAR.linear(), Sees(), DT)          # on a flat road the preview shows nothing
    passive = js.closed_loop_poles(CAR.linear(), js.controllers.passive(), DT)
    np.testing.assert_allclose(np.sort_complex(poles.eigenvalues), np.sort_complex(passive.eigenvalues), atol=1e-12)
    q = _arrays(keys, "delayed", 0.1)
    first = js.simulate(CAR, Recorder(periods=100), q[:, :51], DT, speed=SPEED)
    then = js.simulate(CAR, Recorder(periods=100), q[:, 50:], DT, speed=SPEED, continue_from=first)
    assert np.all(np.asarray(then.controller_state[0]) == 100)    # the recorder's count went on
