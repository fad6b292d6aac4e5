"""Importers: lane resampling, TFRecord/protobuf decoding, and the three sources against the real
files in ../shared/data (skipped when that folder is absent). Known values were read once with an
independent reader (google.protobuf with a hand-built descriptor for Waymo; plain `json` for
GPUDrive; the XML text for CommonRoad) and hard-coded here."""

from __future__ import annotations

import argparse
import logging
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from model.data.importers import DataImportError, register
from model.data.lanes import resample_polylines
from model.data.shards import read_manifest, read_shard
from model.data.womd import crc32c, masked_crc32c, parse_scenario, read_scenarios
from model.scene import AgentType, SignalState

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
WOMD = DATA / "womd" / "motion_data_one_scenario.tfrecord"
GPUDRIVE = DATA / "waymo_gpudrive"
GPU_TL = GPUDRIVE / "processed__debug__gpudrive__tfrecord-00001-of-00150_c9bbd79edc48bbcb.json"
GPU_SHORT = GPUDRIVE / "processed__examples__tfrecord-00000-of-00150_78.json"
NGSIM = DATA / "ngsim_commonroad"

needs_data = pytest.mark.skipif(
    not DATA.is_dir(), reason="../shared/data absent (third-party data not shipped)"
)


def _check_shards(out: Path) -> dict:
    m = read_manifest(out)
    for e in m["shards"] + m["history_only"]:
        sh = read_shard(out / e["file"], e)
        scene, future = sh.window(0)
        scene.validate()
        assert future.state.shape[:2] == (scene.num_agents, 80)
    return m


# ---- no data needed ----------------------------------------------------------------------------
def test_resample_polylines_pieces_and_spacing():
    line = np.stack([np.linspace(0, 50, 6), np.zeros(6)], -1)  # 50 m
    short = np.array([[0.0, 0.0], [0.0, 31.0]])  # 31 m: samples 0..30 and the end
    dup = np.array([[1.0, 1.0], [1.0, 1.0]])  # no length: dropped
    xy, valid, src = resample_polylines([line, dup, short], spacing=2.0, points=16)
    assert src.tolist() == [0, 0, 2, 2]
    assert valid.sum(1).tolist() == [16, 11, 16, 2]
    np.testing.assert_allclose(xy[0, :, 0], np.arange(16) * 2.0)
    np.testing.assert_allclose(xy[1, 0], xy[0, 15])  # pieces share their boundary point
    np.testing.assert_allclose(xy[1, 10], [50.0, 0.0])  # the end is kept exactly
    np.testing.assert_allclose(xy[3, :2], [[0.0, 30.0], [0.0, 31.0]])
    assert not xy[~valid].any()


def test_crc32c_check_value():
    assert crc32c(b"123456789") == 0xE3069283
    assert crc32c(b"") == 0


def _varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b, v = v & 0x7F, v >> 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


def _key(field: int, wt: int) -> bytes:
    return _varint(field << 3 | wt)


def _len(field: int, payload: bytes) -> bytes:
    return _key(field, 2) + _varint(len(payload)) + payload


def _tiny_scenario(steps: int = 12) -> bytes:
    """A Scenario with one vehicle moving at 10 m/s along +x, one lane, one signal."""
    tracks = b""
    states = b""
    for t in range(steps):
        st = (_key(2, 1) + struct.pack("<d", 100.0 + t) + _key(3, 1) + struct.pack("<d", -5.0)
              + _key(5, 5) + struct.pack("<f", 4.5) + _key(6, 5) + struct.pack("<f", 1.8)
              + _key(8, 5) + struct.pack("<f", 0.25) + _key(9, 5) + struct.pack("<f", 10.0)
              + _key(11, 0) + _varint(1))  # fmt: skip
        states += _len(3, st)
    tracks = _len(2, _key(1, 0) + _varint(7) + _key(2, 0) + _varint(1) + states)
    pts = b"".join(_len(8, _key(1, 1) + struct.pack("<d", x) + _key(2, 1) + struct.pack("<d", -5.0))
                   for x in (90.0, 140.0))  # fmt: skip
    lane = _key(1, 1) + struct.pack("<d", 25.0) + pts + _len(10, _varint(12) + _varint(13))  # packed exits
    feature = _len(8, _key(1, 0) + _varint(11) + _len(3, lane))
    stop = _key(1, 1) + struct.pack("<d", 130.0) + _key(2, 1) + struct.pack("<d", -5.0)
    dyn = b"".join(_len(7, _len(1, _key(1, 0) + _varint(11) + _key(2, 0) + _varint(6) + _len(3, stop)))
                   for _ in range(steps))  # fmt: skip
    ts = _len(1, struct.pack(f"<{steps}d", *(0.1 * t for t in range(steps))))  # packed doubles
    return (ts + _len(5, b"tiny") + tracks + dyn + feature + _key(10, 0) + _varint(10) + _key(6, 0) + _varint(0)
            + _len(11, _key(1, 0) + _varint(0)))  # fmt: skip


def _tfrecord(*records: bytes) -> bytes:
    out = b""
    for r in records:
        n = struct.pack("<Q", len(r))
        out += n + struct.pack("<I", masked_crc32c(n)) + r + struct.pack("<I", masked_crc32c(r))
    return out


def test_protobuf_decoder_on_a_hand_encoded_scenario(tmp_path):
    sc = parse_scenario(_tiny_scenario())
    assert (sc.scenario_id, len(sc.tracks), len(sc.timestamps_seconds), sc.current_time_index) == (
        "tiny",
        1,
        12,
        10,
    )
    assert sc.tracks[0].id == 7 and sc.tracks[0].states[3, 0] == 103.0 and sc.tracks[0].states[3, 9] == 1.0
    assert sc.lanes[0].id == 11 and sc.lanes[0].exit_lanes == [12, 13] and sc.lanes[0].speed_limit_mph == 25.0
    assert sc.dynamic_map_states[0][0].state == 6 and sc.tracks_to_predict == [(0, 0)]

    from model.data.womd import import_womd

    path = tmp_path / "tiny.tfrecord"
    path.write_bytes(_tfrecord(_tiny_scenario()))
    m = import_womd([path], tmp_path / "out")
    _check_shards(tmp_path / "out")
    sh = read_shard(tmp_path / "out" / m["shards"][0]["file"])
    scene, future = sh.window(0)
    assert scene.agent_state[0, -1].tolist() == pytest.approx([0.0, 0.0, 0.25, 10.0])
    assert scene.signal_state[0].tolist() == [int(SignalState.GREEN)] * 11
    assert scene.lane_attr[0, -2].item() == pytest.approx(25.0 * 0.44704)
    assert future.valid[0].tolist() == [True] + [False] * 79  # 12 steps: one future step


def test_tfrecord_crc_and_garbage(tmp_path):
    good = _tfrecord(_tiny_scenario())
    bad = tmp_path / "bad.tfrecord"
    bad.write_bytes(good[:-20] + bytes([good[-20] ^ 0xFF]) + good[-19:])
    with pytest.raises(DataImportError, match="bad.tfrecord: data CRC mismatch"):
        list(read_scenarios(bad))
    assert len(list(read_scenarios(bad, verify_crc=False))) == 1  # a flipped double still decodes
    junk = tmp_path / "junk.tfrecord"
    junk.write_bytes(b"this is not a tfrecord file at all")
    with pytest.raises(DataImportError, match="junk.tfrecord"):
        list(read_scenarios(junk))


def test_cli_register_and_bad_file(tmp_path, caplog):
    parser = argparse.ArgumentParser(prog="tsdit-sumo")
    register(parser.add_subparsers(dest="command", required=True))
    bad = tmp_path / "scene.json"
    bad.write_text("{not json")
    args = parser.parse_args(["import", "gpudrive", str(bad), "--out", str(tmp_path / "o")])
    with caplog.at_level(logging.ERROR):
        assert args.func(args) == 2
    assert "scene.json: not JSON" in caplog.text
    rec = tmp_path / "tiny.tfrecord"
    rec.write_bytes(_tfrecord(_tiny_scenario()))
    args = parser.parse_args(["import", "womd", str(rec), "--out", str(tmp_path / "w")])
    assert args.func(args) == 0 and (tmp_path / "w" / "manifest.json").is_file()


# ---- real files --------------------------------------------------------------------------------
@needs_data
def test_womd_counts_and_known_values(tmp_path):
    from model.data.womd import import_womd

    (sc,) = list(read_scenarios(WOMD))
    assert sc.scenario_id == "637f20cafde22ff8"
    assert (len(sc.tracks), len(sc.timestamps_seconds), len(sc.lanes)) == (83, 91, 199)
    assert sc.current_time_index == 10 and len(sc.dynamic_map_states) == 91
    tr = sc.tracks[0]
    assert tr.id == 1580 and tr.object_type == 1
    assert tr.states[10, 0] == -7792.00341796875 and tr.states[10, 1] == -6685.171875
    lane = next(ln for ln in sc.lanes if ln.id == 154)
    assert lane.speed_limit_mph == 15.0 and lane.exit_lanes == [158]
    assert {ls.lane: ls.state for ls in sc.dynamic_map_states[10]}[443] == 4  # LANE_STATE_STOP

    m = import_womd([WOMD], tmp_path)
    assert m["counts"]["scenes"] == m["counts"]["windows"] == m["counts"]["windows_full_future"] == 1
    assert import_womd([WOMD], tmp_path / "strided", stride=10)["counts"]["windows"] == 8  # now at 10, 20, ..., 80
    assert "non-commercial" in m["licence"]
    _check_shards(tmp_path)
    sh = read_shard(tmp_path / m["shards"][0]["file"])
    scene, future = sh.window(0)
    assert scene.num_history == 11 and scene.num_signals == 12
    a = 0  # track 1580 is valid at the current step, so it is the first agent kept
    xy = scene.agent_state[a, -1, :2].double() + scene.origin
    np.testing.assert_allclose(xy.numpy(), [-7792.00341796875, -6685.171875], atol=1e-3)
    assert scene.agent_state[a, -1, 2].item() == pytest.approx(-1.5452821254730225)
    np.testing.assert_allclose(scene.origin.numpy(), sc_origin(sc), atol=1e-9)
    assert bool(scene.predicted.all() == scene.agent_valid[:, -1].all())
    assert int(scene.signal_state[2, -1]) == int(SignalState.RED)  # lane 443 is the 3rd signal


def sc_origin(sc) -> np.ndarray:
    pts = [t.states[10, :2] for t in sc.tracks if t.object_type in (1, 2, 3) and t.states[10, 9] > 0.5]
    return np.mean(pts, axis=0)


@needs_data
def test_gpudrive_counts_known_values_and_short_scenes(tmp_path):
    from model.data.gpudrive import import_gpudrive, read_gpudrive

    raw, c = read_gpudrive(GPU_TL)
    assert (c["objects"], c["steps"], c["lanes"], len(raw.signal_lane)) == (56, 91, 111, 14)
    assert raw.extra["heading_unit"] == "deg"  # an older Nocturne export
    np.testing.assert_allclose(raw.xy[2, 10], [-4393.1728515625, 4569.6171875])
    assert raw.yaw[2, 10] == pytest.approx(math.radians(-129.83856298962743))
    assert raw.speed[2, 10] == pytest.approx(math.hypot(-2.1484375, -2.67578125))
    assert raw.agent_type[2] == AgentType.PASSENGER

    short, c = read_gpudrive(GPU_SHORT)
    assert (c["objects"], c["steps"], c["lanes"]) == (12, 11, 69) and short.extra["heading_unit"] == "rad"

    files = sorted(GPUDRIVE.glob("*.json"))
    m = import_gpudrive(files, tmp_path)
    assert m["counts"]["scenes"] == 25 and m["counts"]["history_only_scenes"] == 3
    assert len(m["shards"]) == 22 and len(m["history_only"]) == 3
    _check_shards(tmp_path)
    e = next(e for e in m["history_only"] if e["scene_id"] == "fcb5b4973f486e78")
    scene, future = read_shard(tmp_path / e["file"], e).window(0)
    assert not future.valid.any() and scene.num_agents == int(short.valid.any(1).sum()) == 10


@needs_data
def test_a_gpudrive_stride_cuts_later_windows_whose_futures_end_with_the_scene(tmp_path):
    from model.data.gpudrive import import_gpudrive, read_gpudrive

    m = import_gpudrive([GPU_TL], tmp_path, stride=20)
    (e,) = m["shards"]
    assert e["windows"] == 4  # now at steps 10, 30, 50, 70 of 91
    raw, _ = read_gpudrive(GPU_TL)
    shard = read_shard(tmp_path / e["file"], e)
    for w, now in enumerate([10, 30, 50, 70]):
        scene, future = shard.window(w)
        assert future.valid[:, 90 - now :].sum() == 0  # past the scene's last step
        origin = scene.origin.numpy()
        here = scene.agent_valid[:, -1].numpy()  # [A] the window's agents valid now ...
        got = scene.agent_state[here, -1, :2].numpy() + origin
        want = raw.xy[raw.valid[:, now], now]  # ... are the scene's agents valid at `now`
        np.testing.assert_allclose(np.sort(got, axis=0), np.sort(want, axis=0), atol=1e-3)
        later = future.valid[:, 4].numpy()  # five steps on, of the agents seen in the history
        got = future.state[later, 4, :2].numpy() + origin
        seen = raw.valid[:, now - 10 : now + 1].any(1) & raw.valid[:, now + 5]
        np.testing.assert_allclose(np.sort(got, axis=0), np.sort(raw.xy[seen, now + 5], axis=0), atol=1e-3)


@needs_data
def test_commonroad_counts_and_known_values(tmp_path):
    pytest.importorskip("commonroad", reason="commonroad-io not installed (extra 'import')")
    from model.data.commonroad import import_commonroad, read_commonroad

    raw, c = read_commonroad(NGSIM / "USA_US101-3_3_T-1.xml")
    assert (c["obstacles"], c["lanelets"], c["steps"]) == (12, 12, 32)
    assert raw.agent_ids[0] == 363 and raw.dt == pytest.approx(0.1)
    np.testing.assert_allclose(raw.xy[0, 0], [20.3796, -18.5216])  # <obstacle id="363"> initialState
    assert raw.yaw[0, 0] == pytest.approx(-0.7727) and raw.speed[0, 0] == pytest.approx(10.6621)
    np.testing.assert_allclose(raw.size[0], [4.1148, 2.4079])

    files = sorted(NGSIM.glob("*.xml"))
    m = import_commonroad(files, tmp_path)
    assert m["counts"]["scenes"] == 4 and m["counts"]["agents"] == 67  # the README's 67 cars
    assert "BSD-3-Clause" in m["licence"]
    _check_shards(tmp_path)
    peach = next(e for e in m["shards"] if e["scene_id"] == "USA_Peach-4_8_T-1")
    assert peach["signals"] == 13
    us101 = next(e for e in m["shards"] if e["scene_id"] == "USA_US101-3_3_T-1")
    scene, future = read_shard(tmp_path / us101["file"], us101).window(0)
    assert future.valid.any(0).sum().item() == 21  # 32 steps: a partial future of 21 steps
