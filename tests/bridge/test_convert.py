import numpy as np
import pytest

from bridge.actuate import Actuator
from bridge.convert import (
    centre_to_front,
    front_to_centre,
    signal_chars_to_state,
    sumo_angle_to_yaw,
    wrap_angle,
    yaw_to_sumo_angle,
)
from bridge.network import load_map
from bridge.observe import Observer
from bridge.scenario import load_scenario
from bridge.session import SessionOptions, SumoSession


def test_angle_conversion_matches_sumo_convention():
    # SUMO: 0 deg = north, 90 deg = east (clockwise). Model: yaw 0 = east, pi/2 = north.
    np.testing.assert_allclose(sumo_angle_to_yaw(np.array([0.0, 90.0, 180.0, 270.0])),
                               [np.pi / 2, 0.0, -np.pi / 2, np.pi], atol=1e-12)
    yaw = np.linspace(-3.1, 3.1, 50)
    np.testing.assert_allclose(wrap_angle(sumo_angle_to_yaw(yaw_to_sumo_angle(yaw)) - yaw), 0.0, atol=1e-12)


def test_front_and_centre_are_half_a_length_apart_along_heading():
    front = np.array([[10.0, 5.0], [0.0, 0.0]])
    yaw = np.array([0.0, np.pi / 2])
    length = np.array([4.0, 10.0])
    centre = front_to_centre(front, yaw, length)
    np.testing.assert_allclose(centre, [[8.0, 5.0], [0.0, -5.0]], atol=1e-12)
    np.testing.assert_allclose(centre_to_front(centre, yaw, length), front, atol=1e-12)


def test_signal_characters_map_to_states():
    assert signal_chars_to_state("rRyYgGuos").tolist() == [1, 0, 2, 2, 3, 3, 2, 0, 1]


def test_box_centre_and_yaw_round_trip_through_sumo(grid_cfg, tmp_path):
    """A box centre and yaw written through the bridge come back from SUMO within 1 cm / 0.01 rad."""
    scenario = load_scenario(grid_cfg)
    map_ = load_map(scenario.net_file, cache_dir=tmp_path)
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api = sim.api
        obs = Observer(api, map_, 11, 0.1)
        act = Actuator(api)
        edge = "B0B1"
        shape = np.asarray(api.lane.getShape(f"{edge}_0"))
        direction = (shape[-1] - shape[0]) / np.linalg.norm(shape[-1] - shape[0])
        yaw = float(np.arctan2(direction[1], direction[0]))
        api.route.add("probe_route", [edge])
        api.vehicle.add("probe", "probe_route", departPos="5", departLane="0", departSpeed="5")
        sim.step()
        act.take("probe")
        length = api.vehicle.getLength("probe")
        for dist in (20.0, 21.5, 23.0):
            centre = shape[0] + dist * direction  # box centre on the lane's centre line
            act.move("probe", edge, 0, centre_to_front(centre[None], np.array([yaw]), np.array([length]))[0], 15.0)
            sim.step()
            frame = obs.read()
            i = frame.ids.index("probe")
            assert np.linalg.norm(frame.xy[i] - centre) < 0.01
            assert abs(wrap_angle(frame.yaw[i] - yaw)) < 0.01
            assert api.vehicle.getSpeed("probe") == pytest.approx(15.0)
