"""Tests of lasil_pyg.roads.network / geo on small netgenerate networks (no shared data)."""

from __future__ import annotations

import gzip
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lasil_pyg.roads import network as rn
from lasil_pyg.roads.geo import GeoReference, synthetic_georeference, write_location
from lasil_pyg.roads.network import RoadNetwork, load_evaluation_edges
from lasil_pyg.roads.surface import RoadSurface


@pytest.fixture(scope="session")
def net_dir(tmp_path_factory) -> Path:
    """A 3x3 two-lane grid with guessed lights, as .net.xml and .net.xml.gz."""
    sumolib = pytest.importorskip("sumolib")
    d = tmp_path_factory.mktemp("roads")
    out = d / "grid.net.xml"
    subprocess.run([sumolib.checkBinary("netgenerate"), "--grid", "--grid.number", "3",
                    "--grid.length", "100", "--default.lanenumber", "2", "--tls.guess", "true",
                    "-o", str(out)], check=True, capture_output=True)
    with open(out, "rb") as f, gzip.open(d / "grid.net.xml.gz", "wb") as g:
        shutil.copyfileobj(f, g)
    return d


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("LASIL_PYG_CACHE", str(tmp_path_factory.getbasetemp() / "netcache"))


@pytest.fixture
def net(net_dir) -> RoadNetwork:
    return RoadNetwork.load(net_dir / "grid.net.xml")


def _route(net: RoadNetwork, n: int) -> list[int]:
    """A connected route of n edges without U-turns, starting at edge 0."""
    route = [0]
    while len(route) < n:
        cand = [int(s) for s in net.successors(route[-1])
                if net.edge_to[s] != net.edge_from[route[-1]]]
        route.append(cand[0])
    return route


def test_arrays_consistent(net):
    E, L, J = net.n_edges, len(net.lane_ids), len(net.junction_ids)
    assert E == 24 and not any(e.startswith(":") for e in net.edge_ids)
    assert [net.edge_index[e] for e in net.edge_ids] == list(range(E))
    for name in ("edge_from", "edge_to", "edge_num_lanes", "edge_width", "edge_speed",
                 "edge_length", "edge_lane_length"):
        assert getattr(net, name).shape == (E,), name
    assert net.edge_from.dtype == np.int32 and net.edge_width.dtype == np.float32
    assert 0 <= net.edge_from.min() and net.edge_to.max() < J
    assert (net.edge_num_lanes == 2).all()
    np.testing.assert_allclose(net.edge_width, 2 * rn.DEFAULT_LANE_WIDTH, rtol=1e-6)
    normal = net.lane_edge >= 0
    assert (net.lane_edge < 0).any(), "internal lanes are kept"
    assert np.bincount(net.lane_edge[normal], minlength=E).tolist() == net.edge_num_lanes.tolist()
    lane_sum = np.bincount(net.lane_edge[normal], weights=net.lane_length[normal], minlength=E)
    np.testing.assert_allclose(net.edge_lane_length, lane_sum, rtol=1e-5)
    assert len(net.lane_shape) == L and all(s.shape[1] == 2 for s in net.lane_shape)
    assert [net.lane_index_of[x] for x in net.lane_ids] == list(range(L))
    assert net.junction_xy.shape == (J, 2) and len(net.junction_shape) == J
    # centre line: the mean of the two lanes, i.e. on the lanes' common border
    for e in range(E):
        lanes = np.flatnonzero(net.lane_edge == e)
        np.testing.assert_allclose(net.edge_shape[e], np.mean([net.lane_shape[k] for k in lanes],
                                                              axis=0))
    # connections and the CSR adjacency agree
    C = len(net.conn_from_edge)
    assert C > 0 and len(net.conn_tl) == C and net.conn_link_index.shape == (C,)
    assert (net.conn_via >= 0).all() and (net.lane_edge[net.conn_via] == -1).all()
    pairs = set(zip(net.conn_from_edge.tolist(), net.conn_to_edge.tolist()))
    csr = {(e, int(s)) for e in range(E) for s in net.successors(e)}
    assert csr == pairs
    assert {(int(p), e) for e in range(E) for p in net.predecessors(e)} == pairs
    assert len(net.succ_ptr) == E + 1 and net.succ_ptr[-1] == len(net.succ_idx)
    # topology: a successor starts where its predecessor ends
    assert all(net.edge_from[b] == net.edge_to[a] for a, b in pairs)


def test_gz_identical_and_caches(net_dir, net, monkeypatch, tmp_path):
    gz = RoadNetwork.load(net_dir / "grid.net.xml.gz")
    assert gz is not net and gz.edge_ids == net.edge_ids and gz.lane_ids == net.lane_ids
    for name in ("edge_width", "lane_length", "conn_via", "succ_idx", "junction_xy"):
        np.testing.assert_array_equal(getattr(gz, name), getattr(net, name))
    assert RoadNetwork.load(str(net_dir / "grid.net.xml")) is net  # memoised
    # disk cache: a fresh process (empty memo) gets the same content from the npz ...
    monkeypatch.setenv("LASIL_PYG_CACHE", str(tmp_path))
    monkeypatch.setattr(rn, "_MEMO", {})
    first = RoadNetwork.load(net_dir / "grid.net.xml")
    pkl = list(tmp_path.glob("roadnet-*.npz"))
    assert len(pkl) == 1
    monkeypatch.setattr(rn, "_MEMO", {})
    again = RoadNetwork.load(net_dir / "grid.net.xml")
    assert again.edge_ids == first.edge_ids
    np.testing.assert_array_equal(again.lane_shape[3], first.lane_shape[3])
    # ... and a corrupt cache file is ignored and rewritten
    pkl[0].write_bytes(b"not a pickle")
    monkeypatch.setattr(rn, "_MEMO", {})
    with pytest.warns(UserWarning, match="ignoring unusable network cache"):
        rebuilt = RoadNetwork.load(net_dir / "grid.net.xml")
    assert rebuilt.edge_ids == first.edge_ids
    assert pkl[0].read_bytes() != b"not a pickle"


def test_traffic_lights(net):
    assert set(net.tl_programs) == set(np.unique([t for t in net.conn_tl if t]))
    for tl_id, prog in net.tl_programs.items():
        assert isinstance(prog, rn.TLProgram) and prog.tl_id == tl_id
        assert prog.phases and all(d > 0 for d, _ in prog.phases)
        assert prog.cycle == pytest.approx(sum(d for d, _ in prog.phases))
        controlled = net.tl_controlled_edges(tl_id)
        links = [i for v in controlled.values() for i in v]
        assert len({len(s) for _, s in prog.phases}) == 1
        assert max(links) < len(prog.phases[0][1])
        j = net.junction_ids.index(tl_id)  # netgenerate names lights after their junction
        assert all(net.edge_to[e] == j for e in controlled)
    with pytest.raises(KeyError, match="nope"):
        net.tl_controlled_edges("nope")


def test_surface_distances(net):
    assert isinstance(net, RoadSurface)
    centres = np.concatenate(net.lane_shape)
    np.testing.assert_array_equal(net.distance_to_road(centres), 0.0)
    assert net.on_road(centres).all()
    # d metres to the right of the outermost lane (index 0) in the middle of an edge
    e = 0
    lane = int(np.flatnonzero((net.lane_edge == e) & (net.lane_index == 0))[0])
    a, b = net.lane_shape[lane][0], net.lane_shape[lane][-1]
    t = (b - a) / np.linalg.norm(b - a)
    right = np.array([t[1], -t[0]])
    mid = (a + b) / 2
    d = np.array([0.0, 0.5, 1.0, 2.5])
    pts = mid + (net.lane_width[lane] / 2 + d)[:, None] * right
    np.testing.assert_allclose(net.distance_to_road(pts), d, atol=1e-9)
    assert net.on_road(pts, tol=0.6).tolist() == [True, True, False, False]
    far = np.array([[1e4, 1e4]])
    assert net.distance_to_road(far)[0] > 1e4


def test_projection(net):
    rng = np.random.default_rng(0)
    xmin, ymin, xmax, ymax = net.bounds
    p = np.stack([rng.uniform(xmin - 20, xmax + 20, 3000),
                  rng.uniform(ymin - 20, ymax + 20, 3000)], axis=1)
    d = net.distance_to_road(p)
    assert (d == 0).any() and (d > 0).any()
    q = net.project_to_road(p)
    assert q.shape == p.shape and q.dtype == np.float64
    np.testing.assert_array_equal(q[d == 0], p[d == 0])  # inside points unchanged
    np.testing.assert_array_equal(net.distance_to_road(q), 0.0)  # lands on the surface
    moved = np.linalg.norm(q - p, axis=1)
    np.testing.assert_allclose(moved[d > 0], d[d > 0] + rn.PROJECTION_INSET, atol=1e-9)
    q32 = net.project_to_road(p.astype(np.float32))
    assert q32.dtype == np.float32
    assert net.on_road(q32).all()
    assert net.project_to_road(np.zeros((0, 2))).shape == (0, 2)
    # the fast path (raster, box search) agrees with plain shapely
    import shapely

    union = shapely.union_all(net.surface_polygons)
    np.testing.assert_allclose(d, shapely.distance(union, shapely.points(p)), atol=1e-9)
    with pytest.raises(ValueError, match="shape"):
        net.distance_to_road(np.zeros((3, 3)))


def test_nearest_edge(net):
    normal = np.flatnonzero(net.lane_edge >= 0)
    mids = np.array([net.lane_shape[k].mean(axis=0) for k in normal])
    edge, dist = net.nearest_edge(mids)
    np.testing.assert_array_equal(edge, net.lane_edge[normal])
    np.testing.assert_array_equal(dist, 0.0)
    internal = np.flatnonzero(net.lane_edge < 0)
    pts = np.array([net.junction_xy[net.edge_to[0]]])
    e_all, _ = net.nearest_edge(pts, include_internal=True)
    e_norm, d_norm = net.nearest_edge(pts)
    assert len(internal) and e_all[0] == -1 and e_norm[0] >= 0 and d_norm[0] > 0


def test_route_polyline(net):
    route = _route(net, 4)
    xy, w, e, s = net.route_polyline(route, ds=1.0)
    M = len(xy)
    assert xy.shape == (M, 2) and w.shape == e.shape == s.shape == (M,)
    assert xy.dtype == w.dtype == s.dtype == np.float32 and e.dtype == np.int32
    step = np.diff(s)
    np.testing.assert_allclose(step[:-1], 1.0, atol=1e-4)
    assert 0 < step[-1] <= 1.0 + 1e-4
    chord = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert chord.max() <= 1.0 + 1e-4 and chord[:-1].min() > 0.5  # continuous, no jumps
    assert e[0] == route[0] and e[-1] == route[-1]
    order = [route.index(x) for x in e]
    assert np.all(np.diff(order) >= 0) and set(e.tolist()) == set(route)
    np.testing.assert_allclose(w, 2 * rn.DEFAULT_LANE_WIDTH, rtol=1e-5)
    assert net.distance_to_road(xy).max() < 1e-3
    xy2, *_ = net.route_polyline(route, ds=2.5)
    assert abs(len(xy2) - (M - 1) / 2.5) <= 2
    # the polyline ends where the last edge's centre line ends
    np.testing.assert_allclose(xy[-1], net.edge_shape[route[-1]][-1], atol=1e-3)


def test_route_not_connected(net):
    a = 0
    b = next(x for x in range(net.n_edges) if x != a and not net.is_connected(a, x))
    with pytest.raises(ValueError, match=f"{net.edge_ids[a]}.*{net.edge_ids[b]}"):
        net.route_polyline([a, b])
    xy, *_ = net.route_polyline([a, b], check_connected=False)
    assert len(xy) > 2
    with pytest.raises(ValueError, match="out of range"):
        net.route_polyline([0, net.n_edges])


def test_load_errors(tmp_path):
    missing = tmp_path / "nothere.net.xml"
    with pytest.raises(FileNotFoundError, match="nothere.net.xml"):
        RoadNetwork.load(missing)
    garbage = tmp_path / "garbage.net.xml"
    garbage.write_text("this is <not xml")
    with pytest.raises(ValueError, match="garbage.net.xml"):
        RoadNetwork.load(garbage)
    routes = tmp_path / "routes.net.xml.gz"
    routes.write_bytes(gzip.compress(b'<routes><vehicle id="a" depart="0"/></routes>'))
    with pytest.raises(ValueError, match="routes.net.xml.gz.*<routes>"):
        RoadNetwork.load(routes)
    empty = tmp_path / "empty.net.xml"
    empty.write_text("")
    with pytest.raises(ValueError, match="empty.net.xml"):
        RoadNetwork.load(empty)


def test_geo_reference(net_dir, net, tmp_path):
    assert net.geo is None
    with pytest.raises(ValueError, match="geo-reference"):
        net.require_geo()
    geo = synthetic_georeference(net.bounds)
    assert geo == GeoReference.default_for(net.bounds)  # deterministic
    out = write_location(net_dir / "grid.net.xml", tmp_path / "geo.net.xml.gz", geo)
    gnet = RoadNetwork.load(out)
    g = gnet.require_geo()
    assert g.proj_params == geo.proj_params and g.net_offset == geo.net_offset
    np.testing.assert_array_equal(gnet.lane_shape[5], net.lane_shape[5])  # coordinates kept
    # the network lies in downtown Athens
    lon, lat = g.xy_to_lonlat(*net.junction_xy.T)
    assert (23.70 < lon).all() and (lon < 23.77).all()
    assert (37.96 < lat).all() and (lat < 38.00).all()
    # round trips
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-50, 250, 500), rng.uniform(-50, 250, 500)
    lon, lat = g.xy_to_lonlat(x, y)
    x2, y2 = g.lonlat_to_xy(lon, lat)
    np.testing.assert_allclose(x2, x, atol=1e-6)
    np.testing.assert_allclose(y2, y, atol=1e-6)
    lon2, lat2 = g.xy_to_lonlat(x2, y2)
    np.testing.assert_allclose(lon2, lon, atol=1e-9)
    np.testing.assert_allclose(lat2, lat, atol=1e-9)
    # x = easting + offset
    from pyproj import Transformer

    t = Transformer.from_crs("EPSG:4326", g.proj_params, always_xy=True)
    east, north = t.transform(lon[:3], lat[:3])
    np.testing.assert_allclose(east + g.net_offset[0], x[:3], atol=1e-6)
    np.testing.assert_allclose(north + g.net_offset[1], y[:3], atol=1e-6)
    # rewriting in place (plain file) works too
    plain = tmp_path / "plain.net.xml"
    shutil.copy(net_dir / "grid.net.xml", plain)
    write_location(plain, plain, geo)
    assert 'projParameter="+proj=utm +zone=34' in plain.read_text()


def test_area_and_evaluation_edges(net, tmp_path):
    ids = net.edge_ids[:5]
    m = net.area_mask(ids)
    assert m.dtype == bool and m.shape == (net.n_edges,) and m.sum() == 5
    assert net.area_mask().all()
    inner = net.area_mask(bbox=(-20, -20, 120, 120))
    assert 0 < inner.sum() < net.n_edges
    assert all((net.edge_shape[e] <= 120).all() for e in np.flatnonzero(inner))
    assert (net.area_mask(ids, bbox=(-20, -20, 120, 120)) == (m & inner)).all()
    with pytest.raises(ValueError, match="unknown edge"):
        net.area_mask(["no_such_edge"])
    f = tmp_path / "eval.txt"
    f.write_text("# header\n# edge_id\tlane_length_m\n"
                 + "".join(f"{e}\t{net.edge_lane_length[i]:.3f}\n" for i, e in enumerate(ids)))
    assert load_evaluation_edges(f) == ids
    lengths = rn.load_evaluation_edge_lengths(f)
    assert lengths[ids[0]] == pytest.approx(float(net.edge_lane_length[0]), abs=1e-3)
    f.write_text("a\t1.0\nb\tx\n")
    with pytest.raises(ValueError, match=r"eval.txt:2"):
        load_evaluation_edges(f)


def test_pickle_roundtrip(net):
    import pickle

    net.distance_to_road(np.zeros((1, 2)))  # build the surface first
    clone = pickle.loads(pickle.dumps(net))
    assert clone.edge_ids == net.edge_ids and clone.n_edges == net.n_edges
    p = np.random.default_rng(2).uniform(-20, 220, (200, 2))
    np.testing.assert_array_equal(clone.project_to_road(p), net.project_to_road(p))
    np.testing.assert_array_equal(clone.nearest_edge(p)[0], net.nearest_edge(p)[0])


def _tree_nearest_edge(net, p):
    """The polygon-tree answer alone (what nearest_edge returned before its cell index)."""
    import shapely

    tree, lane_of = net._lane_polygon_tree(False)
    res, dist = tree.query_nearest(shapely.points(p), return_distance=True, all_matches=False)
    edge, d = np.full(len(p), -1, np.int32), np.full(len(p), np.inf)
    edge[res[0]], d[res[0]] = net.lane_edge[lane_of[res[1]]], dist
    return edge, d


def test_nearest_edge_cells_answer_as_the_polygon_tree(net):
    """Points in a cell inside one edge's lanes (and touching no other edge) are answered
    from the raster, the rest by the tree: edges and distances equal the tree's alone,
    on lane interiors, lane borders, junctions and far away."""
    rng = np.random.default_rng(5)
    normal = np.flatnonzero(net.lane_edge >= 0)
    pts = []
    for k in normal:  # along every lane, across its whole width and a bit beyond
        s = np.asarray(net.lane_shape[k], np.float64)
        t = rng.uniform(0, 1, 300)
        base = s[0] + t[:, None] * (s[-1] - s[0])
        d = (s[-1] - s[0]) / max(np.linalg.norm(s[-1] - s[0]), 1e-9)
        off = rng.uniform(-0.8, 0.8, 300) * float(net.lane_width[k])
        pts.append(base + off[:, None] * np.array([-d[1], d[0]]))
    pts.append(rng.uniform(-60, 260, (3000, 2)))
    pts.append(net.junction_xy[rng.integers(len(net.junction_xy), size=200)]
               + rng.normal(0, 3, (200, 2)))
    p = np.concatenate(pts)
    cells, _ = net._edge_cells()
    hit = np.isin(net.surface.cell_index(p), cells)
    assert 0.3 < hit.mean() < 0.95  # both paths are exercised
    edge, dist = net.nearest_edge(p)
    ref_edge, ref_dist = _tree_nearest_edge(net, p)
    np.testing.assert_array_equal(edge, ref_edge)
    np.testing.assert_array_equal(dist, ref_dist)
    assert edge.dtype == np.int32 and dist.dtype == np.float64
    e0, d0 = net.nearest_edge(np.zeros((0, 2)))
    assert e0.shape == d0.shape == (0,)
    with pytest.raises(ValueError, match="NaN"):
        net.nearest_edge(np.full((2, 2), np.nan))


def test_edge_cells_are_cached_on_disk_and_checked(net_dir, monkeypatch, tmp_path):
    monkeypatch.setenv("LASIL_PYG_CACHE", str(tmp_path))
    rn._MEMO.clear()  # a fresh load each time (not the memoised network of other tests)
    first = RoadNetwork.load(net_dir / "grid.net.xml", use_cache=True)
    rn._MEMO.clear()
    lin, edge = first._edge_cells()
    files = list(tmp_path.glob("roadedgecells-*.npz"))
    assert len(files) == 1 and len(lin) > 0

    def no_build(*a, **k):
        raise AssertionError("rebuilt although cached")

    monkeypatch.setattr(rn, "_label_edge_cells", no_build)
    again = RoadNetwork.load(net_dir / "grid.net.xml", use_cache=True)
    rn._MEMO.clear()
    lin2, edge2 = again._edge_cells()
    np.testing.assert_array_equal(lin2, lin)
    np.testing.assert_array_equal(edge2, edge)
    # a cache file with indices out of range is not trusted: warned and rebuilt
    monkeypatch.undo()
    monkeypatch.setenv("LASIL_PYG_CACHE", str(tmp_path))
    header = {"kind": "roadedgecells", "format": rn._DISK_FORMAT,
              "version": rn._EDGE_CELLS_VERSION, "key": again._content_key}
    rn._write_npz(files[0], header, {"lin": lin, "edge": np.full_like(edge, 10 ** 6)})
    third = RoadNetwork.load(net_dir / "grid.net.xml", use_cache=True)
    rn._MEMO.clear()
    with pytest.warns(UserWarning, match="rebuilding"):
        lin3, edge3 = third._edge_cells()
    np.testing.assert_array_equal(edge3, edge)


def test_edge_cells_leave_out_cells_two_edges_touch():
    """Overlapping lane polygons of two edges: no cell in or next to the overlap is
    labelled (there the tree decides), cells well inside one edge's polygon are."""
    import shapely

    a = shapely.box(0.0, 0.0, 10.0, 3.0)   # edge 0
    b = shapely.box(8.0, 0.0, 20.0, 3.0)   # edge 1, overlapping a on 8 <= x <= 10
    c = shapely.box(20.0, 0.0, 30.0, 3.0)  # edge 1 again (its union with b)
    cell = 0.5
    lin, edge = rn._label_edge_cells(np.array([a, b, c], dtype=object), np.array([0, 1, 1]),
                                     (-1.0, -1.0), cell, (10, 70))
    nx = 70
    x = -1.0 + (lin % nx + 0.5) * cell
    y = -1.0 + (lin // nx + 0.5) * cell
    assert np.all(np.diff(lin) > 0) and edge.dtype == np.int32
    half = cell * np.sqrt(0.5)
    # every labelled cell lies fully inside its edge and away from the other edge
    assert np.all((edge == 0) == (x < 8.0))
    assert np.all(x[edge == 0] + half <= 8.0) and np.all(x[edge == 1] - half >= 10.0)
    assert np.all((y - half >= 0.0) & (y + half <= 3.0))
    # across the seam of edge 1's two boxes (x = 20) its cells are labelled
    assert np.any((edge == 1) & (np.abs(x - 20.0) < cell))
