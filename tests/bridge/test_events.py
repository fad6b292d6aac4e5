import numpy as np

from bridge.events import EventLog


def test_coded_events_are_logged_and_counted_as_one_add_per_cause_in_the_codes_order(tmp_path):
    names = {1: "leader_gap", 2: "red_light", 5: "speed_limit"}
    codes = np.array([5, 0, 1, 5, 2, 1, 0, 3, 9])  # (0, 3 and 9 name no cause: no event)
    vids = [f"v{j}" for j in range(len(codes))]
    xy = np.arange(2 * len(codes), dtype=np.float64).reshape(-1, 2) + 0.5
    (tmp_path / "one").mkdir()
    (tmp_path / "each").mkdir()
    one, each = EventLog(tmp_path / "one"), EventLog(tmp_path / "each")
    one.add_coded("intervention", codes, names, 12.3, vids, xy)
    for c in sorted(names):
        hit = np.flatnonzero(codes == c)
        each.add("intervention", names[c], 12.3, [vids[j] for j in hit], xy[hit])
    one.close()
    each.close()
    assert one.counts == each.counts
    assert one.counts["intervention"] == {"leader_gap": 2, "red_light": 1, "speed_limit": 2}
    text = one.path.read_text()
    assert text == each.path.read_text()
    assert text.splitlines()[1:3] == ["12.30,v2,intervention,leader_gap,4.50,5.50",
                                      "12.30,v5,intervention,leader_gap,10.50,11.50"]  # fmt: skip


def test_an_event_where_a_mask_is_set_is_logged_as_an_add_of_those_vehicles_and_none_for_an_empty_mask(tmp_path):
    vids = ["a", "b", "c", "d"]
    xy = np.arange(8, dtype=np.float64).reshape(-1, 2) + 0.25
    mask = np.array([False, True, False, True])
    (tmp_path / "where").mkdir()
    (tmp_path / "add").mkdir()
    where, add = EventLog(tmp_path / "where"), EventLog(tmp_path / "add")
    where.add_where("intervention", "box_overlap", 1.0, vids, mask, xy)
    where.add_where("intervention", "reverse", 1.0, vids, np.zeros(4, dtype=bool), xy)
    add.add("intervention", "box_overlap", 1.0, ["b", "d"], xy[[1, 3]])
    where.close()
    add.close()
    assert where.counts == add.counts and where.counts["intervention"] == {"box_overlap": 2}
    assert where.path.read_text() == add.path.read_text()
    assert where.path.read_text().splitlines()[1] == "1.00,b,intervention,box_overlap,2.25,3.25"
