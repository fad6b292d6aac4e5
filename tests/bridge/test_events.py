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
