"""The trajectory type (jaxsusp.engine.trajectory): its help gives every field's shape, order and units."""

import jaxsusp as js


def test_trajectory_and_summary_help_give_shapes_order_units_and_the_tyre():
    import pydoc

    from jaxsusp import metrics

    text = " ".join(pydoc.render_doc(js.Trajectory, renderer=pydoc.plaintext).split()).replace(" | ", " ")
    for field, expect in (("body_accel", "(..., N, 3) body accelerations: heave [m/s^2], pitch [rad/s^2], roll"),
                          ("suspension_deflection", "(..., N, 4) z_i - zu_i [m] (FL, FR, RL, RR)"),
                          ("suspension_velocity", "(..., N, 4) dz_i - dzu_i [m/s] (FL, FR, RL, RR)"),
                          ("tyre_deflection", "(..., N, 4) zu_i - q_i [m] (FL, FR, RL, RR)"),
                          ("u", "(..., N, 4) actuator forces U_1..U_4 [N] acting on the car at ``t[k]`` (FL, FR, RL, RR)"),
                          ("command", "(..., N, 4) the controller's force commands [N]"),
                          ("q", "(..., N, 4) road heights under the wheels q_1..q_4 [m]"),
                          ("x", "(..., N, 14) state in the order of article eq 9: heave z [m]")):
        assert f"{field}: {expect}" in text, field
    assert "1 front-left, 2 front-right, 3 rear-left, 4 rear-right" in text
    doc = " ".join(metrics.summary.__doc__.split())
    assert "unphysical" not in doc and "tyre_liftoff=True)`` it is the share of the time a wheel is in the air" in doc
