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


def test_the_vehicle_table_marks_the_frames_vehicles_among_a_few_ids_by_their_rows():
    from bridge.observe import VehicleTable

    table = VehicleTable(t_history=11, origin=np.zeros(2))
    table.slot_of.update({"a": 3, "b": 0, "c": 7})  # (as `admit` would have placed them)
    frame_slot = np.array([7, 3, 0])  # the frame's vehicles: c, a, b
    assert table.among(frame_slot, ["a", "x"]).tolist() == [False, True, False]  # (x: not in the table)
    assert table.among(frame_slot, {"b": 1, "c": 2}).tolist() == [True, False, True]
    assert table.among(frame_slot, set()).tolist() == [False, False, False]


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


def test_a_vehicles_own_stop_line_is_the_link_sumo_names_as_its_next_signal(grid_cfg, tmp_path):
    """`read_own_signals` against SUMO's `getNextTLS`: where the next signal on a vehicle's route is at
    the end of its lane, the row's link is the one SUMO names (light and link index); elsewhere (on a
    junction, or the next signal further on) it is OWN_SIGNAL_NONE."""
    from bridge.observe import read_own_signals
    from model.scene import OWN_SIGNAL_NONE

    scenario = load_scenario(grid_cfg)
    map_ = load_map(scenario.net_file, cache_dir=tmp_path)
    at_end = elsewhere = 0
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api = sim.api
        obs = Observer(api, map_, 11, 0.1)
        layout = obs.signals
        offset = dict(zip(layout.tls_ids, np.cumsum([0] + [len(api.trafficlight.getRedYellowGreenState(t))
                                                           for t in layout.tls_ids])))  # fmt: skip
        for k in range(400):
            sim.step()
            if k % 10:
                continue
            ids = obs.read().ids
            rows = read_own_signals(api, layout, ids)
            for vid, row in zip(ids, rows.tolist()):
                lane = api.vehicle.getLaneID(vid)
                to_end = api.lane.getLength(lane) - api.vehicle.getLanePosition(vid)
                nxt = api.vehicle.getNextTLS(vid)
                if nxt and not lane.startswith(":") and abs(nxt[0][2] - to_end) < 1e-6:
                    tls, link, _dist, state = nxt[0]
                    assert row >= 0, vid
                    assert layout.char_index[row] == offset[tls] + link, vid
                    assert layout.in_lane[row] == lane
                    at_end += 1
                else:
                    assert row == OWN_SIGNAL_NONE, (vid, lane, nxt)
                    elsewhere += 1
    assert at_end > 300 and elsewhere > 20
