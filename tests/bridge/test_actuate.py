import numpy as np

from bridge.actuate import Actuator
from bridge.loop import Loop
from bridge.scenario import load_scenario
from bridge.session import SessionOptions, SumoSession


class _Counting:
    """A `setSpeed` that counts the commands it passes on."""

    def __init__(self, fn):
        self.fn, self.sent = fn, []

    def __call__(self, vid, speed):
        self.sent.append((vid, speed))
        return self.fn(vid, speed)


def test_a_speed_command_equal_to_the_last_is_not_sent_again_and_still_holds(grid_cfg):
    """SUMO keeps a `setSpeed` until the next one, so `advance_all` sends only the commands that
    differ from a vehicle's last: a vehicle told to stand twice gets one command and stands on; a
    new speed is sent and driven; a vehicle handed back and taken again gets its command anew."""
    scenario = load_scenario(grid_cfg)
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        for _ in range(150):
            sim.step()
        api = sim.api
        ids = [v for v in api.vehicle.getIDList() if api.vehicle.getSpeed(v) > 2.0][:4]  # SUMO's would drive on
        assert len(ids) == 4
        act = Actuator(api)
        counting = act.vehicle.setSpeed = _Counting(act.vehicle.setSpeed)
        for vid in ids:
            act.take(vid)
        errors = Loop._traci_errors()
        assert act.advance_all(ids, np.zeros(4), errors) == []
        assert len(counting.sent) == 4
        for _ in range(20):  # stand for 2 s on a single command each
            assert act.advance_all(ids, np.zeros(4), errors) == []
            sim.step()
        assert len(counting.sent) == 4
        assert [api.vehicle.getSpeed(v) for v in ids] == [0.0] * 4
        speeds = np.array([0.0, 0.5, 0.0, 0.5])
        act.advance_all(ids, speeds, errors)
        assert counting.sent[4:] == [(ids[1], 0.5), (ids[3], 0.5)]
        sim.step()
        assert [api.vehicle.getSpeed(v) for v in ids] == speeds.tolist()
        act.release(ids[0])
        act.take(ids[0])
        act.advance_all(ids, speeds, errors)
        assert counting.sent[6:] == [(ids[0], 0.0)]
