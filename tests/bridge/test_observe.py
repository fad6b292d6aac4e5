import subprocess
import sys

import numpy as np
import pytest

from bridge.network import load_map
from bridge.observe import SignalLayout, SignalReader
from bridge.session import SessionOptions, SumoSession, sumo_environment, sumo_home


def _actuated_grid(root):
    """A 3x3 grid whose lights are actuated (they extend green while vehicles come), with traffic."""
    env = {**__import__("os").environ, **sumo_environment()}
    run = lambda cmd: subprocess.run(cmd, cwd=root, check=True, capture_output=True, env=env)  # noqa: E731
    run([str(sumo_home() / "bin" / "netgenerate"), "--grid", "--grid.number", "3", "--grid.length", "150",
         "--default-junction-type", "traffic_light", "--tls.default-type", "actuated", "--seed", "3", "-o", "a.net.xml"])  # fmt: skip
    run([sys.executable, str(sumo_home() / "tools" / "randomTrips.py"), "-n", "a.net.xml", "-o", "a.trips.xml",
         "-r", "a.rou.xml", "--seed", "3", "-e", "300", "-p", "0.7", "--validate"])  # fmt: skip
    cfg = root / "a.sumocfg"
    cfg.write_text('<configuration><input><net-file value="a.net.xml"/><route-files value="a.rou.xml"/></input>'
                   '<time><step-length value="0.1"/></time></configuration>')  # fmt: skip
    return cfg


@pytest.mark.parametrize("network", ["bundled_static_grid", "actuated_grid"])
def test_signal_states_read_at_switches_only_equal_a_full_read_at_every_step(network, grid_cfg, tmp_path):
    """The reader asks SUMO only for lights whose logic is due to switch; over 3,000 steps its states
    and state strings equal reading every light at every step, for static and actuated programs."""
    cfg = grid_cfg if network == "bundled_static_grid" else _actuated_grid(tmp_path)
    from bridge.scenario import load_scenario

    map_ = load_map(load_scenario(cfg).net_file, cache_dir=tmp_path)
    changes = 0
    with SumoSession(SessionOptions(config=cfg, out_dir=None)) as sim:
        api = sim.api
        layout = SignalLayout.read(api, map_)
        reader = SignalReader(layout, 0.1)
        assert layout.tls_ids
        last = None
        for _ in range(3000):
            sim.step()
            state, chars = reader.read(api, api.simulation.getTime())
            full_state, full_chars = layout.state(api)
            assert chars == full_chars
            np.testing.assert_array_equal(state, full_state)
            changes += last is not None and chars != last
            last = chars
    assert changes > 10  # the lights did switch while it ran
