import numpy as np
import pytest
import sumolib

from bridge.errors import InputError
from bridge.network import build_map, load_map
from model.data.lanes import resample_polylines


def _point_to_polyline(p, shape):
    a, b = shape[:-1], shape[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    return np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1))


def test_lane_pieces_lie_on_sumolib_shapes_and_cover_each_lane(grid_cfg, tmp_path):
    net_file = grid_cfg.parent / "grid.net.xml"
    m = build_map(net_file, spacing=2.0, points=16)
    net = sumolib.net.readNet(str(net_file), withInternal=True)
    assert len(m.lane_ids) == sum(len(e.getLanes()) for e in net.getEdges(withInternal=True))
    xy = m.lane_xy.astype(np.float64) + m.origin
    for li, lid in enumerate(m.lane_ids):
        shape = np.asarray(net.getLane(lid).getShape())[:, :2]
        pieces = np.flatnonzero(m.lane_of_piece == li)
        pts = np.concatenate([xy[p][m.lane_valid[p]] for p in pieces])
        assert max(_point_to_polyline(p, shape) for p in pts) < 1e-3
        np.testing.assert_allclose(pts[0], shape[0], atol=1e-3)
        np.testing.assert_allclose(pts[-1], shape[-1], atol=1e-3)
        spacing = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        assert spacing.max() <= 2.0 + 1e-3


def test_resampling_cuts_long_polylines_into_bounded_pieces():
    xy, valid, poly = resample_polylines([np.array([[0.0, 0.0], [100.0, 0.0]])], spacing=2.0, points=16)
    assert xy.shape == (4, 16, 2) and poly.tolist() == [0, 0, 0, 0]  # 100 m / 30 m per piece
    assert valid[:3].all() and valid[3].sum() == 6  # the last piece: 90..100 m
    np.testing.assert_allclose(xy[3][valid[3]][-1], [100.0, 0.0])


def test_map_cache_is_reused_and_matches_a_fresh_build(grid_cfg, tmp_path):
    net_file = grid_cfg.parent / "grid.net.xml"
    a = load_map(net_file, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("map-*.npz"))) == 1
    b = load_map(net_file, cache_dir=tmp_path)
    np.testing.assert_array_equal(a.lane_xy, b.lane_xy)
    np.testing.assert_array_equal(a.lane_ids, b.lane_ids)
    assert len(a.junction_shapes) == len(b.junction_shapes)


def test_network_without_drivable_lanes_is_refused(tmp_path):
    net = tmp_path / "walk.net.xml"
    net.write_text(
        '<net version="1.20"><location netOffset="0,0" convBoundary="0,0,100,0" origBoundary="0,0,100,0" projParameter="!"/>'
        '<edge id="e" from="a" to="b"><lane id="e_0" index="0" allow="pedestrian" speed="2" length="100" shape="0,0 100,0"/></edge>'
        '<junction id="a" type="dead_end" x="0" y="0" incLanes="" intLanes="" shape="0,1 0,-1"/>'
        '<junction id="b" type="dead_end" x="100" y="0" incLanes="e_0" intLanes="" shape="100,1 100,-1"/></net>'
    )
    with pytest.raises(InputError, match="no drivable lanes"):
        build_map(net)
