"""Faults provoked for real: a SUMO process killed mid-run, a policy that emits NaN for some agents."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bridge.config import RunConfig
from bridge.loop import Loop
from bridge.policies import ConstantVelocityPolicy, Plan


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _children_with(text: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
                if cmd.split(" ")[0].endswith("/bin/sumo") and text in cmd:
                    pids.append(int(d.name))
            except OSError:
                continue
    return pids


def test_sumo_killed_mid_run_exits_3_with_valid_summary(grid_cfg, tmp_path):
    out, port = tmp_path / "out", _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "run", str(grid_cfg), "--policy", "cv", "--port", str(port),
         "--steps", "100000", "--out", str(out)],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.time() + 60
    sumo = []
    while not sumo and time.time() < deadline:
        time.sleep(0.3)
        sumo = [p for p in _children_with(f"--remote-port {port}") if p != proc.pid]
    fcd = out / "fcd.xml"
    while not (fcd.exists() and fcd.stat().st_size > 100_000) and time.time() < deadline:
        time.sleep(0.2)  # SUMO has written a good part of the run
    for pid in sumo:
        os.kill(pid, signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 3
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("tsdit-sumo:")]
    assert len(lines) == 1 and "SUMO" in lines[0] and "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["steps"] > 0


class _NaNForSome(ConstantVelocityPolicy):
    """Constant velocity, but every third predicted agent's plan is NaN."""

    def plan(self, scene, seed):
        p = super().plan(scene, seed)
        xy = p.xy.copy()
        xy[::3] = np.nan
        return Plan(p.rows, xy, p.yaw, p.speed, np.isfinite(xy).all(-1))


def test_non_finite_outputs_are_handed_back_and_the_rest_proceed(grid_cfg, tmp_path):
    cfg = RunConfig(scenario=str(grid_cfg), policy="cv", steps=300, out=str(tmp_path), progress=False)
    s = Loop(cfg, policy=_NaNForSome()).run()
    assert s["events"]["handbacks"]["non_finite"] > 100
    assert s["learned_vehicle_steps"] > s["events"]["handbacks"]["non_finite"]


def test_disk_full_gives_one_line_error_and_keeps_the_last_complete_summary(grid_cfg, tmp_path, capsys):
    import pytest

    from bridge.cli import main

    disk = tmp_path / "small"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        out = disk / "out"
        assert main(["run", str(grid_cfg), "--policy", "cv", "--steps", "20", "--no-fcd", "--out", str(out)]) == 0
        first = json.loads((out / "summary.json").read_text())
        capsys.readouterr()
        rc = main(["run", str(grid_cfg), "--policy", "cv", "--steps", "3000", "--out", str(out)])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 3
        assert len(err) == 1 and "No space left on device" in err[0] and "Traceback" not in err[0]
        # the summary on disk is complete, never half a file: the interrupted run's where it still fit,
        # else the last complete one
        last = json.loads((out / "summary.json").read_text())
        assert last == first or (last["interrupted"] and last["steps"] < 3000)
        assert not list(out.glob(".summary.json.*")) and not list(out.glob(".interventions.csv.*"))
        rows = (out / "interventions.csv").read_text().splitlines()  # whole rows only, or the last run's file
        assert rows[0] == "time_s,vehicle,kind,cause,x,y" and all(len(r.split(",")) == 6 for r in rows)
    finally:
        subprocess.run(["umount", str(disk)], check=False)


class _RemovesAVehicle(ConstantVelocityPolicy):
    """Constant velocity; while planning (after the read, before the write) it removes one learned
    vehicle it plans for from SUMO for real, as a policy that calls SUMO itself may."""

    calls_sumo = True  # (says so: the loop checks which vehicles are left after each plan)

    def __init__(self):
        super().__init__()
        self.removed = []

    def plan(self, scene, seed):
        import libsumo

        p = super().plan(scene, seed)
        ids = libsumo.vehicle.getIDList()  # (the frame's ids: nothing changed since the read)
        if len(p.rows) > 3 and len(self.removed) < 5:
            vid = ids[int(p.rows[1])]
            libsumo.vehicle.remove(vid)
            self.removed.append(vid)
        return p


def test_vehicle_removed_between_read_and_write_is_counted_and_the_run_goes_on(grid_cfg, tmp_path):
    policy = _RemovesAVehicle()
    cfg = RunConfig(scenario=str(grid_cfg), policy="cv", steps=300, out=str(tmp_path), progress=False)
    s = Loop(cfg, policy=policy).run()
    assert len(policy.removed) == 5
    assert s["events"]["handbacks"]["vanished"] == 5
    assert s["steps"] == 300
