"""tuned_parameters.json: a good file rebuilt, a broken or garbled one named with the key."""

import os

import pytest

from jaxsusp import io, tune
from tuning_helpers import fake_skyhook


def _tuned_file(out):
    p = fake_skyhook()
    os.makedirs(out, exist_ok=True)
    saved = dict(start_configuration=tune.start_configuration(p), raw={"c_sky": 0.25})
    io.write_json_atomic(os.path.join(out, "tuned_parameters.json"), saved)
    return saved


def test_load_tuned_rebuilds_a_good_file(tmp_path):
    _tuned_file(tmp_path)
    vehicle, controller = tune.load_tuned(tmp_path)
    assert float(controller.c_sky) > float(tune.start_controller("skyhook").c_sky)


def test_a_file_written_before_the_anti_roll_bars_is_the_car_without_them(tmp_path):
    saved = _tuned_file(tmp_path)
    start = saved["start_configuration"]
    assert start["vehicle"]["arb_front"] == 0.0 and start["controller"]["model"]["arb_rear"] == 0.0
    for car in (start["vehicle"], start["controller"]["model"]):
        del car["arb_front"], car["arb_rear"]
    io.write_json_atomic(os.path.join(tmp_path, "tuned_parameters.json"), saved)
    vehicle, controller = tune.load_tuned(tmp_path)
    for car in (vehicle, controller.model):
        assert float(car.arb_front) == float(car.arb_rear) == 0.0


@pytest.mark.parametrize("damage, named", [
    (lambda s: s["raw"].pop("c_sky"), "c_sky"),
    (lambda s: s["raw"].update(c_sky="abc"), "c_sky"),
    (lambda s: s["raw"].update(c_sky=[1.0, 2.0]), "c_sky"),
    (lambda s: s.pop("start_configuration"), "start_configuration"),
    (lambda s: s["start_configuration"]["controller"].pop("u_max"), "u_max"),
    (lambda s: s["start_configuration"].update(family="rocket"), "family"),
    (lambda s: s["start_configuration"]["vehicle"].update(m=-5.0), "tuned_parameters.json"),
])
def test_a_broken_tuned_parameters_file_is_named_with_the_key(tmp_path, damage, named):
    saved = _tuned_file(tmp_path)
    damage(saved)
    io.write_json_atomic(os.path.join(tmp_path, "tuned_parameters.json"), saved)
    with pytest.raises(io.BrokenFileError, match="tuned_parameters.json") as e:
        tune.load_tuned(tmp_path)
    assert named in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("text", ["", "{not json", "[1, 2]", "\xff\xfe"])
def test_a_garbled_tuned_parameters_file_is_named(tmp_path, text):
    (tmp_path / "tuned_parameters.json").write_bytes(text.encode("latin-1"))
    with pytest.raises(io.BrokenFileError, match="tuned_parameters.json"):
        tune.load_tuned(tmp_path)
    with pytest.raises(io.BrokenFileError, match="tuned_parameters.json"):
        tune.load_tuned(tmp_path / "missing")
