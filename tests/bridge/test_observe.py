import numpy as np

from bridge.network import load_map
from bridge.observe import Frame, Observer
from bridge.scenario import load_scenario
from bridge.session import SessionOptions, SumoSession


def test_the_signal_history_holds_the_last_steps_states_oldest_first(grid_cfg, tmp_path):
    """The history is a ring (no copy of [S, T_h] each step); read out, it is the states of the last
    T_h steps in order, zeros (unknown) before the first."""
    scenario = load_scenario(grid_cfg)
    map_ = load_map(scenario.net_file, cache_dir=tmp_path)
    seen = []
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        obs = Observer(sim.api, map_, 11, 0.1)
        assert obs.signals.num_signals > 0
        checked = 0
        for k in range(1000):
            sim.step()
            seen.append(obs.read().signal_state.copy())
            window = ([np.zeros_like(seen[0])] * 11 + seen)[-11:]
            if k < 3 or len({w.tobytes() for w in window}) > 1:  # the start, and around each switch
                np.testing.assert_array_equal(obs.signal_history(), np.stack(window, axis=1))  # [S, T_h]
                checked += 1
    assert checked > 20  # the lights switched while it ran


def test_a_frame_finds_its_vehicles_rows_and_speeds_by_id():
    frame = Frame(time_s=0.0, ids=("a", "b", "c"), slot=np.arange(3), xy=np.zeros((3, 2)), yaw=np.zeros(3),
                  speed=np.array([1.5, 0.0, 7.25]), signal_state=np.zeros(0, np.int64))  # fmt: skip
    assert frame.rows_of(["c", "x", "a"]).tolist() == [2, -1, 0]
    assert frame.speed_of(["c", "x", "a"]).tolist() == [7.25, 0.0, 1.5]  # 0 where not in the frame
    assert frame.speed_of([]).shape == (0,)
    assert frame.id_set == {"a", "b", "c"}
    empty = Frame(time_s=0.0, ids=(), slot=np.zeros(0, np.int64), xy=np.zeros((0, 2)), yaw=np.zeros(0),
                  speed=np.zeros(0), signal_state=np.zeros(0, np.int64))  # fmt: skip
    assert empty.speed_of(["a"]).tolist() == [0.0]
