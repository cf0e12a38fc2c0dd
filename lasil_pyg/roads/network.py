"""A SUMO road network as plain numpy arrays, with its drivable surface.

:meth:`RoadNetwork.load` parses a ``.net.xml`` / ``.net.xml.gz`` file once per process
(memoised by resolved path and modification time) and caches the parsed arrays on disk
under ``$LASIL_PYG_CACHE`` or ``~/.cache/lasil_pyg`` (``LASIL_PYG_CACHE=off`` disables it).
The disk cache can never execute code: it is an ``.npz`` of plain arrays plus a JSON header
(ids, traffic-light programs, geo-reference), read with ``np.load(allow_pickle=False)``;
its name and header carry the SHA-256 and size of the net file's content and a format
version, and every array's shape, dtype and index range is checked on load. A corrupt,
stale or foreign file is ignored with a warning and rebuilt (pickles of older versions,
``roadnet-*.pkl``, are never opened).

Indexing conventions (see ``docs/architecture.md``):

- edges: non-internal edges in file order; an edge is its index into ``edge_ids``;
- lanes: every lane of every normal and internal edge in file order; internal lanes
  (``function="internal"``, inside junctions) have ``lane_edge == -1``. Lanes of pedestrian
  ``crossing``/``walkingarea`` edges are not drivable and are skipped;
- junctions: every ``<junction>`` in file order (``edge_from``/``edge_to`` index them);
- connections: ``<connection>`` elements between two non-internal edges, in file order.

Centre lines (``edge_shape``) are the mean of the edge's lane shapes, i.e. the middle of the
carriageway the edge's vehicles drive on. (SUMO's own edge ``shape`` attribute is the
reference line the lanes are spread from: with the default ``spreadType="right"`` it is the
*left* border of the edge, the middle of a two-way road, and it runs to the junction centres;
it is therefore used only when an edge has no lane shape.)

Traffic lights: ``tl_programs`` keeps the *first* ``<tlLogic>`` of every traffic-light id
(the program SUMO starts with when the net is loaded without additional programs).

The drivable surface (built lazily on the first surface query, and cached on disk too) is
the union of every lane (normal and internal) buffered by half its width with flat caps,
plus every junction polygon. Queries use a shapely ``STRtree`` over these pieces and a 0.5 m
raster of cells known to lie fully inside the surface, so that most on-road points skip
exact geometry.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import threading
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from lasil_pyg.roads.geo import GeoReference

DEFAULT_LANE_WIDTH = 3.2
"""SUMO's lane width when a lane has no ``width`` attribute (m)."""

PROJECTION_INSET = 1e-3
"""Projected points are placed this far (m) inside the surface boundary (see project_to_road)."""

_PARSE_VERSION = 1  # bump when the parsed content or its layout changes
_SURFACE_VERSION = 3
# the edge cells are cells of the surface raster: a new surface version is a new one here too
_EDGE_CELLS_VERSION = _SURFACE_VERSION * 100 + 1
_DISK_FORMAT = 2  # on-disk cache layout (2: npz + JSON header; 1 was a pickle)
_SKIPPED_FUNCTIONS = ("crossing", "walkingarea")

_MEMO: dict[tuple[str, int], RoadNetwork] = {}
_MEMO_LOCK = threading.Lock()


@dataclass
class TLProgram:
    """One static traffic-light program (``<tlLogic>``).

    ``phases`` is a list of ``(duration s, state string)``; ``state[i]`` is the signal of the
    connection with ``linkIndex == i`` (see :meth:`RoadNetwork.tl_controlled_edges`).
    """

    tl_id: str
    program_id: str
    type: str
    offset: float
    phases: list[tuple[float, str]]

    @property
    def cycle(self) -> float:
        return float(sum(d for d, _ in self.phases))


# ----------------------------------------------------------------------------- helpers
def cache_dir() -> Path | None:
    """Directory of the on-disk network cache, or None when disabled (``LASIL_PYG_CACHE=off``)."""
    env = os.environ.get("LASIL_PYG_CACHE")
    if env is not None and env.strip().lower() in ("", "0", "off", "none", "false"):
        return None
    return Path(env).expanduser() if env else Path.home() / ".cache" / "lasil_pyg"


def _read_bytes(path: Path, raw: bytes | None = None) -> bytes:
    data = path.read_bytes() if raw is None else raw
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as err:
            raise ValueError(f"{path}: corrupt gzip file ({err})") from err
    return data


def _parse_shapes(shapes: list[str], where: str) -> tuple[np.ndarray, np.ndarray]:
    """SUMO shape strings ``"x,y x,y ..."`` (optionally ``x,y,z``) -> flat [P, 2] xy + [S+1] ptr."""
    counts = np.fromiter((s.count(" ") + 1 if s else 0 for s in shapes), dtype=np.int64,
                         count=len(shapes))
    ptr = np.zeros(len(shapes) + 1, dtype=np.int64)
    np.cumsum(counts, out=ptr[1:])
    joined = " ".join(s for s in shapes if s)
    if not joined:
        return np.zeros((0, 2), np.float64), ptr
    n_commas = joined.count(",")
    try:
        if n_commas == ptr[-1]:  # all 2-D: the fast path
            flat = np.array(joined.replace(",", " ").split(), dtype=np.float64)
            return flat.reshape(-1, 2), ptr
        pts = [np.array(p.split(","), dtype=np.float64)[:2] for s in shapes if s
               for p in s.split(" ")]
        return np.array(pts, dtype=np.float64).reshape(-1, 2), ptr
    except ValueError as err:
        raise ValueError(f"{where}: malformed shape attribute ({err})") from err


def _split(flat: np.ndarray, ptr: np.ndarray) -> list[np.ndarray]:
    return [flat[ptr[i]:ptr[i + 1]] for i in range(len(ptr) - 1)]


def _mean_polyline(shapes: list[np.ndarray]) -> np.ndarray:
    """Mean of polylines; polylines with other vertex counts are resampled by arc fraction."""
    shapes = [s for s in shapes if len(s) >= 2]
    if not shapes:
        return np.zeros((0, 2), np.float64)
    n = max(len(s) for s in shapes)
    if all(len(s) == n for s in shapes):
        return np.mean(np.stack(shapes), axis=0)
    ref = next(s for s in shapes if len(s) == n)
    t_ref = _arc_fraction(ref)
    out = [np.stack([np.interp(t_ref, _arc_fraction(s), s[:, k]) for k in range(2)], axis=1)
           for s in shapes]
    return np.mean(np.stack(out), axis=0)


def _arc_fraction(s: np.ndarray) -> np.ndarray:
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(s, axis=0), axis=1))])
    return cum / cum[-1] if cum[-1] > 0 else np.linspace(0.0, 1.0, len(s))


def _csr(src: np.ndarray, dst: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    pairs = np.unique(np.stack([src, dst], axis=1), axis=0) if len(src) else np.zeros((0, 2))
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(pairs[:, 0].astype(np.int64), minlength=n), out=ptr[1:])
    return ptr, pairs[:, 1].astype(np.int32)


# ----------------------------------------------------------------------------- parsing
def _parse_net(path: Path, raw: bytes | None = None) -> dict:
    """Parse a SUMO net file into the plain-array dict a :class:`RoadNetwork` is built from."""
    data = _read_bytes(path, raw)
    edges: list[dict] = []  # normal edges: id, from, to, shape, lanes (list of lane rows)
    lane_rows: list[tuple] = []  # (id, edge index or -1, index, width, length, speed, shape)
    junctions: list[tuple[str, float, float, str]] = []
    conns: list[tuple] = []
    tl_programs: dict[str, TLProgram] = {}
    location: dict[str, str] | None = None
    cur_edge: int | None = None  # -1 internal, -2 skipped, >= 0 normal edge
    cur_tl: TLProgram | None = None
    root_seen = False
    try:
        from io import BytesIO

        for event, el in ET.iterparse(BytesIO(data), events=("start", "end")):
            tag = el.tag
            if event == "start":
                if not root_seen:
                    root_seen = True
                    if tag != "net":
                        raise ValueError(f"{path}: not a SUMO network (root element <{tag}>, "
                                         "expected <net>)")
                    continue
                a = el.attrib
                if tag == "edge":
                    func = a.get("function", "normal")
                    if func == "internal":
                        cur_edge = -1
                    elif func in _SKIPPED_FUNCTIONS:
                        cur_edge = -2
                    else:
                        cur_edge = len(edges)
                        edges.append({"id": a["id"], "from": a.get("from"), "to": a.get("to"),
                                      "shape": a.get("shape", ""), "lanes": []})
                elif tag == "lane" and cur_edge is not None and cur_edge != -2:
                    lane_rows.append((a["id"], cur_edge, int(a.get("index", 0)),
                                      float(a.get("width", DEFAULT_LANE_WIDTH)),
                                      float(a["length"]), float(a.get("speed", 13.89)),
                                      a.get("shape", "")))
                    if cur_edge >= 0:
                        edges[cur_edge]["lanes"].append(len(lane_rows) - 1)
                elif tag == "junction":
                    junctions.append((a["id"], float(a.get("x", 0.0)), float(a.get("y", 0.0)),
                                      a.get("shape", "")))
                elif tag == "connection":
                    f, t = a["from"], a["to"]
                    if not (f.startswith(":") or t.startswith(":")):
                        conns.append((f, t, int(a["fromLane"]), int(a["toLane"]),
                                      a.get("via", ""), a.get("tl", ""),
                                      int(a.get("linkIndex", -1))))
                elif tag == "tlLogic":
                    tl_id = a["id"]
                    cur_tl = TLProgram(tl_id, a.get("programID", "0"), a.get("type", "static"),
                                       float(a.get("offset", 0.0)), [])
                    if tl_id in tl_programs:
                        cur_tl = None  # keep the first program of every light (see docstring)
                    else:
                        tl_programs[tl_id] = cur_tl
                elif tag == "phase" and cur_tl is not None:
                    cur_tl.phases.append((float(a["duration"]), a["state"]))
                elif tag == "location":
                    location = dict(a)
            else:
                if tag == "edge":
                    cur_edge = None
                    el.clear()
                elif tag == "tlLogic":
                    cur_tl = None
                    el.clear()
                elif tag in ("junction", "connection", "type", "roundabout"):
                    el.clear()
    except ET.ParseError as err:
        line = err.position[0] if hasattr(err, "position") else "?"
        raise ValueError(f"{path}: not a valid SUMO net XML file (line {line}: {err})") from err
    except KeyError as err:
        raise ValueError(f"{path}: element without required attribute {err}") from err
    if not root_seen:
        raise ValueError(f"{path}: empty file, not a SUMO network")

    where = str(path)
    # lanes
    lane_ids = [r[0] for r in lane_rows]
    lane_edge = np.array([r[1] for r in lane_rows], dtype=np.int32)
    lane_index = np.array([r[2] for r in lane_rows], dtype=np.int32)
    lane_width = np.array([r[3] for r in lane_rows], dtype=np.float32)
    lane_length = np.array([r[4] for r in lane_rows], dtype=np.float32)
    lane_speed = np.array([r[5] for r in lane_rows], dtype=np.float32)
    lane_xy, lane_ptr = _parse_shapes([r[6] for r in lane_rows], where)
    lane_index_of = {lid: i for i, lid in enumerate(lane_ids)}
    if len(lane_index_of) != len(lane_ids):
        raise ValueError(f"{path}: duplicate lane ids")
    # junctions
    junction_ids = [j[0] for j in junctions]
    junction_index = {jid: i for i, jid in enumerate(junction_ids)}
    junction_xy = np.array([(j[1], j[2]) for j in junctions], dtype=np.float64).reshape(-1, 2)
    junc_xy, junc_ptr = _parse_shapes([j[3] for j in junctions], where)
    # edges
    edge_ids = [e["id"] for e in edges]
    edge_index = {eid: i for i, eid in enumerate(edge_ids)}
    if len(edge_index) != len(edge_ids):
        raise ValueError(f"{path}: duplicate edge ids")
    n_e = len(edges)
    edge_from = np.empty(n_e, np.int32)
    edge_to = np.empty(n_e, np.int32)
    for i, e in enumerate(edges):
        try:
            edge_from[i] = junction_index[e["from"]]
            edge_to[i] = junction_index[e["to"]]
        except KeyError as err:
            raise ValueError(f"{path}: edge {e['id']!r} references unknown junction {err}") from err
        if not e["lanes"]:
            raise ValueError(f"{path}: edge {e['id']!r} has no lanes")
    edge_num_lanes = np.array([len(e["lanes"]) for e in edges], dtype=np.int32)
    edge_width = np.zeros(n_e, np.float32)
    np.add.at(edge_width, lane_edge[lane_edge >= 0], lane_width[lane_edge >= 0])
    edge_lane_length = np.zeros(n_e, np.float32)
    np.add.at(edge_lane_length, lane_edge[lane_edge >= 0], lane_length[lane_edge >= 0])
    edge_speed = np.zeros(n_e, np.float32)
    np.maximum.at(edge_speed, lane_edge[lane_edge >= 0], lane_speed[lane_edge >= 0])
    first_lane = np.array([min(e["lanes"], key=lambda k: lane_index[k]) for e in edges],
                          dtype=np.int64)
    edge_length = lane_length[first_lane] if n_e else np.zeros(0, np.float32)
    edge_attr_xy, edge_attr_ptr = _parse_shapes([e["shape"] for e in edges], where)
    edge_shapes = []
    for i, e in enumerate(edges):
        lanes = [lane_xy[lane_ptr[k]:lane_ptr[k + 1]] for k in e["lanes"]]
        centre = _mean_polyline(lanes)
        if len(centre) < 2:
            centre = edge_attr_xy[edge_attr_ptr[i]:edge_attr_ptr[i + 1]]
        if len(centre) < 2:
            centre = junction_xy[[edge_from[i], edge_to[i]]]
        edge_shapes.append(centre)
    edge_ptr = np.zeros(n_e + 1, np.int64)
    np.cumsum([len(s) for s in edge_shapes], out=edge_ptr[1:])
    edge_xy = np.concatenate(edge_shapes) if edge_shapes else np.zeros((0, 2))
    # connections
    n_c = len(conns)
    conn_from_edge = np.empty(n_c, np.int32)
    conn_to_edge = np.empty(n_c, np.int32)
    conn_via = np.empty(n_c, np.int32)
    for i, (f, t, _, _, via, _, _) in enumerate(conns):
        try:
            conn_from_edge[i] = edge_index[f]
            conn_to_edge[i] = edge_index[t]
        except KeyError as err:
            raise ValueError(f"{path}: connection {f!r} -> {t!r} references unknown edge "
                             f"{err}") from err
        conn_via[i] = lane_index_of.get(via, -1) if via else -1
    geo = GeoReference.from_location(location, where) if location is not None else None
    return {
        "edge_ids": edge_ids,
        "edge_from": edge_from, "edge_to": edge_to, "edge_num_lanes": edge_num_lanes,
        "edge_width": edge_width, "edge_speed": edge_speed,
        "edge_length": np.asarray(edge_length, np.float32),
        "edge_lane_length": edge_lane_length,
        "edge_xy": edge_xy.astype(np.float64), "edge_ptr": edge_ptr,
        "lane_ids": lane_ids, "lane_edge": lane_edge, "lane_index": lane_index,
        "lane_width": lane_width, "lane_length": lane_length, "lane_speed": lane_speed,
        "lane_xy": lane_xy, "lane_ptr": lane_ptr,
        "junction_ids": junction_ids, "junction_xy": junction_xy,
        "junc_xy": junc_xy, "junc_ptr": junc_ptr,
        "conn_from_edge": conn_from_edge, "conn_to_edge": conn_to_edge,
        "conn_from_lane": np.array([c[2] for c in conns], np.int32),
        "conn_to_lane": np.array([c[3] for c in conns], np.int32),
        "conn_via": conn_via, "conn_tl": [c[5] for c in conns],
        "conn_link_index": np.array([c[6] for c in conns], np.int32),
        "tl_programs": tl_programs, "geo": geo,
    }


# ----------------------------------------------------------------------------- disk cache
# Arrays of a parsed network: name -> (dtype, kind of length check). Kinds: "E" edges,
# "L" lanes, "J" junctions, "C" connections, "xy" [n, 2] points, "ptr:<n>:<xy>" offsets.
_NET_ARRAYS: dict[str, tuple[type, str]] = {
    "edge_from": (np.int32, "E"), "edge_to": (np.int32, "E"),
    "edge_num_lanes": (np.int32, "E"), "edge_width": (np.float32, "E"),
    "edge_speed": (np.float32, "E"), "edge_length": (np.float32, "E"),
    "edge_lane_length": (np.float32, "E"), "edge_xy": (np.float64, "xy"),
    "edge_ptr": (np.int64, "ptr:E:edge_xy"),
    "lane_edge": (np.int32, "L"), "lane_index": (np.int32, "L"),
    "lane_width": (np.float32, "L"), "lane_length": (np.float32, "L"),
    "lane_speed": (np.float32, "L"), "lane_xy": (np.float64, "xy"),
    "lane_ptr": (np.int64, "ptr:L:lane_xy"),
    "junction_xy": (np.float64, "J2"), "junc_xy": (np.float64, "xy"),
    "junc_ptr": (np.int64, "ptr:J:junc_xy"),
    "conn_from_edge": (np.int32, "C"), "conn_to_edge": (np.int32, "C"),
    "conn_from_lane": (np.int32, "C"), "conn_to_lane": (np.int32, "C"),
    "conn_via": (np.int32, "C"), "conn_link_index": (np.int32, "C"),
}
_NET_LISTS = ("edge_ids", "lane_ids", "junction_ids", "conn_tl")


def _content_key(raw: bytes) -> str:
    """Cache key of a net file: SHA-256 of its bytes and their length."""
    return f"{hashlib.sha256(raw).hexdigest()}-{len(raw)}"


def _cache_file(cdir: Path, kind: str, key: str) -> Path:
    return cdir / f"{kind}-v{_DISK_FORMAT}-{key}.npz"


def _write_npz(path: Path, header: dict, arrays: dict[str, np.ndarray]) -> None:
    """Atomically write ``arrays`` plus a JSON ``header`` (as uint8 bytes) to ``path``."""
    blob = np.frombuffer(json.dumps(header, separators=(",", ":")).encode(), np.uint8)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.tmp{os.getpid()}.{threading.get_ident()}")
        with open(tmp, "wb") as f:
            np.savez(f, __header__=blob, **arrays)
        os.replace(tmp, path)
    except OSError as err:  # a read-only cache location must not break loading
        warnings.warn(f"lasil_pyg: could not write network cache {path}: {err}", stacklevel=3)


def _read_npz(path: Path, kind: str, version: int, key: str
              ) -> tuple[dict, dict[str, np.ndarray]] | None:
    """``(header, arrays)`` of a cache file, or None when absent or unusable (warned).

    Nothing in the file can run code: ``allow_pickle=False`` refuses object arrays and
    pickles, and the header is JSON. The header must name this ``kind``, disk format,
    content ``version`` and ``key``; the caller validates the arrays.
    """
    if not path.is_file():
        return None
    try:
        obj = np.load(path, allow_pickle=False)
        if not isinstance(obj, np.lib.npyio.NpzFile):
            raise ValueError("not an npz archive")
        with obj as z:
            arrays = {k: z[k] for k in z.files}
        blob = arrays.pop("__header__", None)
        if blob is None or blob.dtype != np.uint8:
            raise ValueError("no JSON header")
        header = json.loads(blob.tobytes().decode())
        want = {"kind": kind, "format": _DISK_FORMAT, "version": version, "key": key}
        got = {k: header.get(k) for k in want} if isinstance(header, dict) else {}
        if got != want:
            raise ValueError(f"header {got} does not match {want}")
        return header, arrays
    except Exception as err:  # noqa: BLE001 - any unusable cache file is rebuilt
        _warn_rebuild(path, err)
        return None


def _warn_rebuild(path: Path, err: object) -> None:
    warnings.warn(f"lasil_pyg: ignoring unusable network cache file {path} ({err}); "
                  "rebuilding it", stacklevel=4)


def _check_array(name: str, a: np.ndarray, dtype: type, shape: tuple) -> None:
    if a.dtype != np.dtype(dtype) or a.ndim != len(shape) or any(
            want is not None and have != want for have, want in zip(a.shape, shape)):
        raise ValueError(f"array {name}: {a.dtype}{list(a.shape)}, expected "
                         f"{np.dtype(dtype)}{[w if w is not None else 'n' for w in shape]}")


def _check_range(name: str, a: np.ndarray, lo: int, hi: int) -> None:
    if len(a) and (int(a.min()) < lo or int(a.max()) >= hi):
        raise ValueError(f"array {name}: values outside [{lo}, {hi})")


def _net_to_disk(data: dict, key: str) -> tuple[dict, dict[str, np.ndarray]]:
    geo = data["geo"]
    header = {
        "kind": "roadnet", "format": _DISK_FORMAT, "version": _PARSE_VERSION, "key": key,
        **{k: list(data[k]) for k in _NET_LISTS},
        "tl_programs": [[t.tl_id, t.program_id, t.type, t.offset,
                         [[float(d), st] for d, st in t.phases]]
                        for t in data["tl_programs"].values()],
        "geo": None if geo is None else {
            "proj_params": geo.proj_params, "net_offset": list(geo.net_offset),
            "conv_boundary": list(geo.conv_boundary), "orig_boundary": list(geo.orig_boundary)},
    }
    return header, {k: np.asarray(data[k]) for k in _NET_ARRAYS}


def _net_from_disk(header: dict, arrays: dict[str, np.ndarray]) -> dict:
    """The parsed-network dict from a cache file's content; ``ValueError`` if inconsistent."""
    data: dict = {}
    for k in _NET_LISTS:
        v = header.get(k)
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise ValueError(f"header field {k}: not a list of strings")
        data[k] = v
    n = {"E": len(data["edge_ids"]), "L": len(data["lane_ids"]),
         "J": len(data["junction_ids"]), "C": len(data["conn_tl"])}
    missing = set(_NET_ARRAYS) - set(arrays)
    if missing:
        raise ValueError(f"arrays missing: {sorted(missing)}")
    for name, (dtype, kind) in _NET_ARRAYS.items():
        a = arrays[name]
        if kind in n:
            _check_array(name, a, dtype, (n[kind],))
        elif kind == "J2":
            _check_array(name, a, dtype, (n["J"], 2))
        elif kind == "xy":
            _check_array(name, a, dtype, (None, 2))
        data[name] = a
    for name, (dtype, kind) in _NET_ARRAYS.items():
        if kind.startswith("ptr:"):
            _, count, xy = kind.split(":")
            a = arrays[name]
            _check_array(name, a, dtype, (n[count] + 1,))
            if a[0] != 0 or a[-1] != len(arrays[xy]) or np.any(np.diff(a) < 0):
                raise ValueError(f"array {name}: not offsets into {xy}")
    for name in ("edge_from", "edge_to"):
        _check_range(name, data[name], 0, n["J"])
    for name in ("conn_from_edge", "conn_to_edge"):
        _check_range(name, data[name], 0, n["E"])
    _check_range("lane_edge", data["lane_edge"], -1, n["E"])
    _check_range("conn_via", data["conn_via"], -1, n["L"])
    tls = {}
    for entry in header.get("tl_programs") or []:
        tl_id, program_id, typ, offset, phases = entry
        tls[str(tl_id)] = TLProgram(str(tl_id), str(program_id), str(typ), float(offset),
                                    [(float(d), str(st)) for d, st in phases])
    data["tl_programs"] = tls
    g = header.get("geo")
    data["geo"] = None if g is None else GeoReference(
        str(g["proj_params"]), tuple(g["net_offset"]), tuple(g["conv_boundary"]),
        tuple(g["orig_boundary"]))
    return data


def _load_cached_net(cdir: Path, key: str) -> dict | None:
    path = _cache_file(cdir, "roadnet", key)
    got = _read_npz(path, "roadnet", _PARSE_VERSION, key)
    if got is None:
        return None
    try:
        return _net_from_disk(*got)
    except Exception as err:  # noqa: BLE001 - inconsistent content: rebuild
        _warn_rebuild(path, err)
        return None


def _surface_to_disk(surf: _Surface, key: str) -> tuple[dict, dict[str, np.ndarray]]:
    wkb = shapely.to_wkb(surf.polys) if len(surf.polys) else np.zeros(0, dtype=object)
    sizes = np.array([len(b) for b in wkb], np.int64)
    header = {"kind": "roadsurf", "format": _DISK_FORMAT, "version": _SURFACE_VERSION,
              "key": key, "raster_shape": list(surf.raster_shape),
              "origin": list(surf.origin), "cell": surf.cell}
    arrays = {
        "wkb": np.frombuffer(b"".join(wkb), np.uint8),
        "wkb_ptr": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        "piece_lane": np.asarray(surf.piece_lane, np.int64),
        "seg_a": np.asarray(surf.seg_a, np.float64).reshape(-1, 2),
        "seg_b": np.asarray(surf.seg_b, np.float64).reshape(-1, 2),
        "raster_bits": np.asarray(surf.raster_bits, np.uint8),
    }
    return header, arrays


def _surface_from_disk(header: dict, arrays: dict[str, np.ndarray], n_lanes: int) -> _Surface:
    """A :class:`_Surface` from a cache file's content; ``ValueError`` if inconsistent."""
    ptr, blob = arrays["wkb_ptr"], arrays["wkb"]
    _check_array("wkb", blob, np.uint8, (None,))
    _check_array("wkb_ptr", ptr, np.int64, (None,))
    if len(ptr) < 1 or ptr[0] != 0 or ptr[-1] != len(blob) or np.any(np.diff(ptr) <= 0):
        raise ValueError("array wkb_ptr: not offsets into wkb")
    k = len(ptr) - 1
    _check_array("piece_lane", arrays["piece_lane"], np.int64, (k,))
    _check_range("piece_lane", arrays["piece_lane"], -1, n_lanes)
    _check_array("seg_a", arrays["seg_a"], np.float64, (None, 2))
    _check_array("seg_b", arrays["seg_b"], np.float64, arrays["seg_a"].shape)
    ny, nx = (int(v) for v in header["raster_shape"])
    if ny < 0 or nx < 0:
        raise ValueError("raster_shape: negative")
    _check_array("raster_bits", arrays["raster_bits"], np.uint8, ((ny * nx + 7) // 8,))
    raw = blob.tobytes()
    polys = shapely.from_wkb([raw[ptr[i]:ptr[i + 1]] for i in range(k)]) if k else \
        np.zeros(0, dtype=object)
    polys = np.asarray(polys, dtype=object)
    if k and not np.all(shapely.get_type_id(polys) == 3):
        raise ValueError("wkb: a piece is not a polygon")
    origin = tuple(float(v) for v in header["origin"])
    return _Surface(polys, arrays["piece_lane"], arrays["seg_a"], arrays["seg_b"],
                    arrays["raster_bits"], (ny, nx), (origin[0], origin[1]),
                    float(header["cell"]))


# ----------------------------------------------------------------------------- surface
def _rasterise_inside(geom, origin: tuple[float, float], cell: float,
                      shape: tuple[int, int]) -> np.ndarray:
    """[ny, nx] bool: cell centres inside the (multi)polygon ``geom`` (even-odd scan lines)."""
    ny, nx = shape
    inside = np.zeros((ny, nx + 1), dtype=np.uint8)
    parts = shapely.get_parts(geom)
    rings = shapely.get_rings(parts[shapely.get_type_id(parts) == 3])
    if len(rings) == 0:
        return inside[:, :nx].astype(bool)
    coords, ring_id = shapely.get_coordinates(rings, return_index=True)
    same = ring_id[1:] == ring_id[:-1]
    p0, p1 = coords[:-1][same], coords[1:][same]
    gx, gy = origin
    y0, y1 = p0[:, 1], p1[:, 1]
    keep = y0 != y1
    p0, p1, y0, y1 = p0[keep], p1[keep], y0[keep], y1[keep]
    lo = np.minimum(y0, y1)
    hi = np.maximum(y0, y1)
    # rows whose centre y_c = gy + (j + 0.5) cell lies in [lo, hi)
    j_lo = np.clip(np.ceil((lo - gy) / cell - 0.5), 0, ny).astype(np.int64)
    j_hi = np.clip(np.ceil((hi - gy) / cell - 0.5), 0, ny).astype(np.int64)
    n_rows = j_hi - j_lo
    seg = np.repeat(np.arange(len(n_rows)), n_rows)
    if len(seg) == 0:
        return inside[:, :nx].astype(bool)
    start = np.repeat(np.cumsum(n_rows) - n_rows, n_rows)
    j = j_lo[seg] + (np.arange(len(seg)) - start)
    yc = gy + (j + 0.5) * cell
    a, b = p0[seg], p1[seg]
    xc = a[:, 0] + (yc - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    k = np.clip(np.ceil((xc - gx) / cell - 0.5), 0, nx).astype(np.int64)
    # parity of crossings at or left of each cell centre = inside (rings are disjoint)
    lin, cnt = np.unique(j * (nx + 1) + k, return_counts=True)
    inside.ravel()[lin[cnt % 2 == 1]] = 1
    np.cumsum(inside, axis=1, dtype=np.uint8, out=inside)
    return (inside[:, :nx] & 1).astype(bool)


def _label_edge_cells(polys: np.ndarray, edge_of: np.ndarray, origin: tuple[float, float],
                      cell: float, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Cells of the raster ``(origin, cell, shape)`` inside exactly one edge's polygons.

    ``polys`` [K] lane polygons, ``edge_of`` [K] their edges. A cell is *inside* edge ``e``
    when its centre is at least the half-diagonal (+ 0.02 m for the chord error of shapely's
    round joins) inside the union of ``e``'s polygons, and *touches* ``e`` when its centre is
    within that distance of it; a cell inside ``e`` that touches no other edge is returned,
    labelled ``e``. Each edge is rasterised on the sub-grid of its bounding box.

    Returns ``(lin [M] int64 sorted, edge [M] int32)``, ``lin = j * nx + k``.
    """
    ny, nx = shape
    margin = cell * np.sqrt(0.5) + 0.02
    inside_lin, inside_edge, touch_lin = [], [], []
    gx, gy = origin
    order = np.argsort(edge_of, kind="stable")
    edges, first = np.unique(edge_of[order], return_index=True)
    for e, group in zip(edges, np.split(order, first[1:])):
        geom = shapely.union_all(polys[group])
        outer = shapely.buffer(geom, margin)
        if shapely.is_empty(outer):
            continue
        xmin, ymin, xmax, ymax = outer.bounds
        k0 = max(int(np.floor((xmin - gx) / cell)) - 1, 0)
        j0 = max(int(np.floor((ymin - gy) / cell)) - 1, 0)
        k1 = min(int(np.ceil((xmax - gx) / cell)) + 1, nx)
        j1 = min(int(np.ceil((ymax - gy) / cell)) + 1, ny)
        if k1 <= k0 or j1 <= j0:
            continue
        sub = (gx + k0 * cell, gy + j0 * cell)
        for geom_, out in ((outer, touch_lin), (shapely.buffer(geom, -margin), inside_lin)):
            jj, kk = np.nonzero(_rasterise_inside(geom_, sub, cell, (j1 - j0, k1 - k0)))
            out.append((jj + j0) * nx + (kk + k0))
            if out is inside_lin:
                inside_edge.append(np.full(len(jj), e, np.int32))
    if not inside_lin:
        return np.zeros(0, np.int64), np.zeros(0, np.int32)
    touched, n_touch = np.unique(np.concatenate(touch_lin), return_counts=True)
    lin, lab = np.concatenate(inside_lin), np.concatenate(inside_edge)
    keep = np.isin(lin, touched[n_touch == 1])
    lin, lab = lin[keep], lab[keep]
    o = np.argsort(lin, kind="stable")
    return lin[o].astype(np.int64), lab[o]


def _edge_cells_from_disk(arrays: dict[str, np.ndarray], n_cells: int, n_edges: int
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``(lin, edge)`` of an edge-cells cache file (ValueError when inconsistent)."""
    lin, edge = arrays.get("lin"), arrays.get("edge")
    if (lin is None or edge is None or lin.dtype != np.int64 or edge.dtype != np.int32
            or lin.ndim != 1 or lin.shape != edge.shape):
        raise ValueError("edge cells: 'lin' int64 [M] and 'edge' int32 [M] expected")
    if len(lin) and (lin[0] < 0 or lin[-1] >= n_cells or np.any(np.diff(lin) <= 0)
                     or edge.min() < 0 or edge.max() >= n_edges):
        raise ValueError("edge cells: indices out of range or not strictly increasing")
    return lin, edge


class _Surface:
    """The drivable surface: pieces + STRtree, union boundary segments + STRtree, raster.

    - ``polys`` [K]: lane polygons (lanes first, ``piece_lane`` = lane index) then junction
      polygons (``piece_lane`` = -1); the surface is their union.
    - ``seg_a``, ``seg_b`` [S, 2]: segments of the union's boundary (exterior and hole
      rings); the nearest surface point of an outside point lies on the nearest segment.
    - raster: bit-packed [ny, nx] grid of ``cell`` m cells lying fully inside the surface.
    """

    def __init__(self, polys: np.ndarray, piece_lane: np.ndarray, seg_a: np.ndarray,
                 seg_b: np.ndarray, raster_bits: np.ndarray, raster_shape: tuple[int, int],
                 origin: tuple[float, float], cell: float):
        self.polys = polys
        self.piece_lane = piece_lane
        self.seg_a = seg_a
        self.seg_b = seg_b
        self.raster_bits = raster_bits
        self.raster_shape = tuple(int(v) for v in raster_shape)
        self.origin = (float(origin[0]), float(origin[1]))
        self.cell = float(cell)
        shapely.prepare(polys)
        self.tree = shapely.STRtree(polys)
        segs = (shapely.linestrings(np.stack([seg_a, seg_b], axis=1)) if len(seg_a)
                else np.zeros(0, dtype=object))
        self.seg_tree = shapely.STRtree(segs)

    def __getstate__(self) -> dict:
        return {k: getattr(self, k) for k in ("polys", "piece_lane", "seg_a", "seg_b",
                                              "raster_bits", "raster_shape", "origin", "cell")}

    def __setstate__(self, s: dict) -> None:
        self.__init__(**s)

    @property
    def raster(self) -> np.ndarray:
        """[ny, nx] bool 'cell fully inside' raster (unpacked copy)."""
        n = self.raster_shape[0] * self.raster_shape[1]
        return np.unpackbits(self.raster_bits, count=n).astype(bool).reshape(self.raster_shape)

    @classmethod
    def build(cls, net: RoadNetwork, cell: float = 0.5) -> _Surface:
        lines, widths, lanes = [], [], []
        for i, s in enumerate(net.lane_shape):
            if len(s) >= 2 and np.linalg.norm(np.diff(s, axis=0), axis=1).sum() > 1e-6:
                lines.append(s)
                widths.append(net.lane_width[i])
                lanes.append(i)
        if lines:
            ids = np.repeat(np.arange(len(lines)), [len(s) for s in lines])
            geoms = shapely.linestrings(np.concatenate(lines), indices=ids)
            lane_polys = shapely.buffer(geoms, np.asarray(widths, np.float64) / 2,
                                        cap_style="flat")
        else:
            lane_polys = np.zeros(0, dtype=object)
        # junction outlines can self-intersect: keep the polygonal parts of the repaired shape
        junc = [g for s in net.junction_shape if len(s) >= 3
                for g in shapely.get_parts(shapely.make_valid(shapely.polygons(s)))
                if g.geom_type == "Polygon" and g.area > 0]
        polys = np.concatenate([np.asarray(lane_polys, dtype=object),
                                np.asarray(junc, dtype=object)]).astype(object)
        piece_lane = np.concatenate([np.asarray(lanes, np.int64),
                                     np.full(len(polys) - len(lanes), -1, np.int64)])
        keep = ~shapely.is_empty(polys)
        polys, piece_lane = polys[keep], piece_lane[keep]
        empty2 = np.zeros((0, 2), np.float64)
        if len(polys) == 0:
            return cls(polys, piece_lane, empty2, empty2, np.zeros(0, np.uint8), (0, 0),
                       (0.0, 0.0), cell)
        union = shapely.union_all(polys)
        parts = shapely.get_parts(union)
        rings = shapely.get_rings(parts[shapely.get_type_id(parts) == 3])  # polygons only
        coords, ring_id = shapely.get_coordinates(rings, return_index=True)
        same = ring_id[1:] == ring_id[:-1]
        seg_a, seg_b = coords[:-1][same], coords[1:][same]
        xmin, ymin, xmax, ymax = union.bounds
        origin = (np.floor(xmin / cell) * cell - cell, np.floor(ymin / cell) * cell - cell)
        nx = int(np.ceil((xmax - origin[0]) / cell)) + 2
        ny = int(np.ceil((ymax - origin[1]) / cell)) + 2
        # a cell is fully inside when its centre is at least the half-diagonal (plus the
        # chord error of shapely's round joins) away from the surface boundary
        eroded = shapely.buffer(union, -(cell * np.sqrt(0.5) + 0.02))
        raster = _rasterise_inside(eroded, origin, cell, (ny, nx))
        return cls(polys, piece_lane, seg_a, seg_b, np.packbits(raster, axis=None), (ny, nx),
                   origin, cell)

    def certainly_inside(self, p: np.ndarray) -> np.ndarray:
        """[n, 2] -> [n] bool, True where the point's raster cell lies inside the surface."""
        out = np.zeros(len(p), bool)
        lin = self.cell_index(p)
        ok = lin >= 0
        lin = lin[ok]
        out[ok] = (self.raster_bits[lin >> 3] >> (7 - (lin & 7)).astype(np.uint8)) & 1
        return out

    def cell_index(self, p: np.ndarray) -> np.ndarray:
        """[n, 2] -> [n] int64 linear index ``j * nx + k`` of each point's raster cell
        (-1 outside the raster or for a non-finite point)."""
        ny, nx = self.raster_shape
        out = np.full(len(p), -1, np.int64)
        if nx == 0:
            return out
        k = np.floor((p[:, 0] - self.origin[0]) / self.cell)
        j = np.floor((p[:, 1] - self.origin[1]) / self.cell)
        ok = (k >= 0) & (k < nx) & (j >= 0) & (j < ny)
        out[ok] = j[ok].astype(np.int64) * nx + k[ok].astype(np.int64)
        return out

    def contains(self, p: np.ndarray) -> np.ndarray:
        """[n, 2] -> [n] bool, exact: point in (or on the boundary of) some piece."""
        out = np.zeros(len(p), bool)
        if len(p) and len(self.polys):
            hit = self.tree.query(shapely.points(p), predicate="intersects")
            out[hit[0]] = True
        return out

    def _project_segments(self, p: np.ndarray, seg: np.ndarray):
        a, b = self.seg_a[seg], self.seg_b[seg]
        ab = b - a
        t = np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
        q = a + np.clip(t, 0.0, 1.0)[:, None] * ab
        return q, np.linalg.norm(p - q, axis=1)

    def nearest_boundary(self, p: np.ndarray, radii: Sequence[float] = (3.0, 15.0)
                         ) -> tuple[np.ndarray, np.ndarray]:
        """[n, 2] -> (nearest point [n, 2] on the surface boundary, distance [n]).

        Fast path, for each radius in turn on the points not resolved yet: every segment
        whose envelope meets the box of half-size ``r`` around the point is projected in
        numpy; when the best one is within ``r`` it is the exact nearest (any closer
        segment would meet the box). Points farther than the last radius use the STRtree's
        nearest-neighbour search.
        """
        n = len(p)
        if len(self.seg_a) == 0:
            return np.full_like(p, np.nan), np.full(n, np.inf)
        q = np.empty_like(p)
        d = np.full(n, np.inf)
        far = np.arange(n)
        for r in radii:
            sub = p[far]
            pi, si = self.seg_tree.query(shapely.box(sub[:, 0] - r, sub[:, 1] - r,
                                                     sub[:, 0] + r, sub[:, 1] + r))
            if len(pi):
                cq, cd = self._project_segments(sub[pi], si)
                order = np.lexsort((cd, pi))  # by point, then distance: first one wins
                first = order[np.concatenate([[True], pi[order][1:] != pi[order][:-1]])]
                d[far[pi[first]]] = cd[first]
                q[far[pi[first]]] = cq[first]
            far = far[d[far] > r]
            if len(far) == 0:
                break
        if len(far):
            res = self.seg_tree.query_nearest(shapely.points(p[far]), all_matches=False)
            seg = np.empty(len(far), np.int64)
            seg[res[0]] = res[1]
            q[far], d[far] = self._project_segments(p[far], seg)
        return q, d


def _as_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"expected points of shape [N, 2], got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("points contain NaN or inf")
    return p


# ----------------------------------------------------------------------------- network
class RoadNetwork:
    """A SUMO road network as arrays (see the module docstring for conventions).

    Use :meth:`RoadNetwork.load`. Arrays (``E`` edges, ``L`` lanes, ``J`` junctions,
    ``C`` connections):

    - ``edge_ids`` [E] list[str], ``edge_index`` dict id -> index, ``n_edges``;
      ``edge_from``, ``edge_to`` [E] int32 (junction indices); ``edge_num_lanes`` [E] int32;
      ``edge_width`` [E] f32 (sum of lane widths); ``edge_speed`` [E] f32 (max lane speed,
      m/s); ``edge_length`` [E] f32 (length of lane 0); ``edge_lane_length`` [E] f32 (sum of
      the lanes' lengths); ``edge_shape`` [E] list of [k, 2] float64 centre lines.
    - ``lane_ids`` [L], ``lane_index_of``; ``lane_edge`` [L] int32 (-1 internal);
      ``lane_index``, ``lane_width``, ``lane_length``, ``lane_speed``; ``lane_shape`` [L].
    - ``junction_ids`` [J], ``junction_xy`` [J, 2], ``junction_shape`` [J] (may be [0, 2]).
    - ``conn_from_edge``, ``conn_to_edge``, ``conn_from_lane``, ``conn_to_lane``,
      ``conn_via`` (lane index or -1), ``conn_link_index`` (-1 if none) [C] int32,
      ``conn_tl`` [C] list[str] ('' if none); CSR ``succ_ptr``/``succ_idx`` and
      ``pred_ptr``/``pred_idx`` of the distinct edge successors / predecessors.
    - ``tl_programs`` dict tl id -> :class:`TLProgram`; ``geo`` :class:`GeoReference` or None.
    """

    def __init__(self, data: dict, path: str | Path = ""):
        self.path = Path(path)
        self.edge_ids: list[str] = data["edge_ids"]
        self.edge_index = {eid: i for i, eid in enumerate(self.edge_ids)}
        self.n_edges = len(self.edge_ids)
        for name in ("edge_from", "edge_to", "edge_num_lanes", "edge_width", "edge_speed",
                     "edge_length", "edge_lane_length", "lane_edge", "lane_index",
                     "lane_width", "lane_length", "lane_speed", "junction_xy",
                     "conn_from_edge", "conn_to_edge", "conn_from_lane", "conn_to_lane",
                     "conn_via", "conn_link_index"):
            setattr(self, name, data[name])
        self.edge_shape: list[np.ndarray] = _split(data["edge_xy"], data["edge_ptr"])
        self.lane_ids: list[str] = data["lane_ids"]
        self.lane_index_of = {lid: i for i, lid in enumerate(self.lane_ids)}
        self.lane_shape: list[np.ndarray] = _split(data["lane_xy"], data["lane_ptr"])
        self.junction_ids: list[str] = data["junction_ids"]
        self.junction_shape: list[np.ndarray] = _split(data["junc_xy"], data["junc_ptr"])
        self.conn_tl: list[str] = data["conn_tl"]
        self.tl_programs: dict[str, TLProgram] = data["tl_programs"]
        self.geo: GeoReference | None = data["geo"]
        self.succ_ptr, self.succ_idx = _csr(self.conn_from_edge, self.conn_to_edge, self.n_edges)
        self.pred_ptr, self.pred_idx = _csr(self.conn_to_edge, self.conn_from_edge, self.n_edges)
        self._content_key = ""
        self._surface: _Surface | None = None
        self._lane_tree: tuple[shapely.STRtree, np.ndarray] | None = None
        self._edge_cell_index: tuple[np.ndarray, np.ndarray] | None = None
        self._lock = threading.Lock()

    # Picklable (e.g. for worker processes): the lock and the lane trees are rebuilt.
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_lock"]
        state["_lane_tree"] = None
        state["_edge_cell_index"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | Path, use_cache: bool = True) -> RoadNetwork:
        """Load a ``.net.xml`` or ``.net.xml.gz`` (memoised per process, cached on disk).

        Raises:
            FileNotFoundError: ``path`` does not exist.
            ValueError: ``path`` is not a (valid) SUMO network file.
        """
        p = Path(path).expanduser()
        if not p.is_file():
            raise FileNotFoundError(f"SUMO network file not found: {p}")
        p = p.resolve()
        memo_key = (str(p), p.stat().st_mtime_ns)
        with _MEMO_LOCK:
            net = _MEMO.get(memo_key)
        if net is not None:
            return net
        raw = p.read_bytes()
        key = _content_key(raw)
        cdir = cache_dir() if use_cache else None
        data = _load_cached_net(cdir, key) if cdir is not None else None
        if data is None:
            data = _parse_net(p, raw)
            if cdir is not None:
                _write_npz(_cache_file(cdir, "roadnet", key), *_net_to_disk(data, key))
        net = cls(data, p)
        net._content_key = key if use_cache else ""
        with _MEMO_LOCK:
            _MEMO[memo_key] = net
        return net

    def require_geo(self) -> GeoReference:
        """The geo-reference; ``ValueError`` when the net has none (``projParameter='!'``)."""
        if self.geo is None:
            raise ValueError(
                f"{self.path}: the network has no geo-reference (<location projParameter='!'>);"
                " lon/lat conversion needs one: give generated nets one with "
                "lasil_pyg.roads.geo.write_location(net, net, synthetic_georeference(bounds))")
        return self.geo

    def __repr__(self) -> str:
        return (f"RoadNetwork({str(self.path)!r}, edges={self.n_edges}, lanes={len(self.lane_ids)}"
                f", junctions={len(self.junction_ids)}, connections={len(self.conn_from_edge)}"
                f", lights={len(self.tl_programs)})")

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of all lane shapes and junctions (m)."""
        pts = [s for s in self.lane_shape if len(s)] + [self.junction_xy]
        allp = np.concatenate(pts) if pts else np.zeros((1, 2))
        return (*allp.min(axis=0).tolist(), *allp.max(axis=0).tolist())  # type: ignore

    # ------------------------------------------------------------------ topology
    def successors(self, e: int) -> np.ndarray:
        """[k] int32 distinct edges reachable from edge ``e`` through one connection."""
        return self.succ_idx[self.succ_ptr[e]:self.succ_ptr[e + 1]]

    def predecessors(self, e: int) -> np.ndarray:
        """[k] int32 distinct edges with a connection into edge ``e``."""
        return self.pred_idx[self.pred_ptr[e]:self.pred_ptr[e + 1]]

    def is_connected(self, a: int, b: int) -> bool:
        return bool(np.any(self.successors(a) == b))

    def tl_controlled_edges(self, tl_id: str) -> dict[int, list[int]]:
        """Edges whose connections light ``tl_id`` controls -> their sorted link indices."""
        if tl_id not in self.tl_programs:
            raise KeyError(f"{self.path}: no traffic light {tl_id!r}")
        out: dict[int, set[int]] = {}
        for i, tl in enumerate(self.conn_tl):
            if tl == tl_id and self.conn_link_index[i] >= 0:
                out.setdefault(int(self.conn_from_edge[i]), set()).add(
                    int(self.conn_link_index[i]))
        return {e: sorted(v) for e, v in out.items()}

    # ------------------------------------------------------------------ surface
    @property
    def surface(self) -> _Surface:
        """The drivable surface (built on first use; cached on disk next to the parse)."""
        if self._surface is None:
            with self._lock:
                if self._surface is None:
                    self._surface = self._build_or_load_surface()
        return self._surface

    def _build_or_load_surface(self) -> _Surface:
        key = self._content_key
        cdir = cache_dir() if key else None
        f = _cache_file(cdir, "roadsurf", key) if cdir is not None else None
        if f is not None:
            got = _read_npz(f, "roadsurf", _SURFACE_VERSION, key)
            if got is not None:
                try:
                    return _surface_from_disk(*got, n_lanes=len(self.lane_ids))
                except Exception as err:  # noqa: BLE001 - inconsistent content: rebuild
                    _warn_rebuild(f, err)
        surf = _Surface.build(self)
        if f is not None:
            _write_npz(f, *_surface_to_disk(surf, key))
        return surf

    @property
    def surface_polygons(self) -> np.ndarray:
        """[K] shapely polygons whose union is the drivable surface."""
        return self.surface.polys

    @property
    def surface_tree(self) -> shapely.STRtree:
        return self.surface.tree

    def _nearest_on_surface(self, p: np.ndarray, want_point: bool):
        """Distance [n] and (optionally) projection [n, 2] of points onto the surface.

        Raster cells fully inside skip all geometry; the rest get an exact inside test on
        the pieces, and outside points the nearest point of the union's boundary.
        """
        surf = self.surface
        dist = np.zeros(len(p), np.float64)
        proj = p.copy() if want_point else None
        todo = np.flatnonzero(~surf.certainly_inside(p))
        if len(todo):
            todo = todo[~surf.contains(p[todo])]
        if len(todo):
            q, d = surf.nearest_boundary(p[todo])
            dist[todo] = d
            if want_point:
                # step PROJECTION_INSET past the boundary along the projection direction
                # (into the surface), so projected points test as on-road even in float32
                step = (q - p[todo]) / np.maximum(d, 1e-300)[:, None]
                proj[todo] = q + PROJECTION_INSET * step
        return dist, proj

    def distance_to_road(self, points: np.ndarray) -> np.ndarray:
        """[N, 2] points (m) -> [N] float64 distance to the drivable surface (0 inside)."""
        return self._nearest_on_surface(_as_points(points), want_point=False)[0]

    def project_to_road(self, points: np.ndarray) -> np.ndarray:
        """[N, 2] points -> [N, 2] nearest surface points (inside points unchanged).

        Outside points move to their nearest point of the surface boundary and then
        ``PROJECTION_INSET`` (1 mm) further along the same direction, i.e. just inside, so
        that ``distance_to_road`` of a projected point is 0 even after float32 rounding.
        The output has the input's floating dtype (float64 for other inputs).
        """
        arr = np.asarray(points)
        proj = self._nearest_on_surface(_as_points(arr), want_point=True)[1]
        dtype = arr.dtype if np.issubdtype(arr.dtype, np.floating) else np.float64
        out = proj.astype(dtype)
        inside_same = np.all(proj == arr, axis=1) if len(arr) else np.zeros(0, bool)
        out[inside_same] = arr[inside_same]  # exact copies of unchanged points
        return out

    def on_road(self, points: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """[N, 2] -> [N] bool, True where the distance to the surface is <= ``tol`` m."""
        return self.distance_to_road(points) <= tol

    def nearest_edge(self, points: np.ndarray,
                     include_internal: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Nearest edge of each point by distance to its lane polygons.

        Args:
            points: [N, 2] network coordinates.
            include_internal: when False (default) only lanes of normal edges are candidates,
                so a point inside a junction gets the closest normal edge; when True,
                points closest to an internal (junction) lane get edge -1.

        Returns:
            ``(edge [N] int32, dist [N] float64)``: edge index and distance (m) to its
            nearest lane polygon (0 when on it).

        The polygon tree answers every point, except (normal edges only) those in a raster
        cell that lies inside one edge's lanes and touches no other edge's (most on-road
        points): that edge at distance 0, the tree's answer there (:func:`_label_edge_cells`,
        built once per network and cached on disk next to the surface).
        """
        p = _as_points(points)
        tree, lane_of = self._lane_polygon_tree(include_internal)
        edge = np.full(len(p), -1, np.int32)
        d = np.full(len(p), np.inf)
        todo = np.arange(len(p))
        if not include_internal and len(p):
            # most points lie well inside one edge's lanes: their raster cell answers
            cells, cell_edge = self._edge_cells()
            lin = self.surface.cell_index(p)
            at = np.minimum(np.searchsorted(cells, lin), max(len(cells) - 1, 0))
            hit = (lin >= 0) & (cells[at] == lin) if len(cells) else np.zeros(len(p), bool)
            edge[hit], d[hit] = cell_edge[at[hit]], 0.0
            todo = np.flatnonzero(~hit)
        if len(todo):
            res, dist = tree.query_nearest(shapely.points(p[todo]), return_distance=True,
                                           all_matches=False)
            edge[todo[res[0]]] = self.lane_edge[lane_of[res[1]]]
            d[todo[res[0]]] = dist
        return edge, d

    def _edge_cells(self) -> tuple[np.ndarray, np.ndarray]:
        """(sorted linear cell index [M] int64, edge [M] int32) of the surface raster cells
        that lie fully inside one normal edge's lane polygons and touch no other normal
        edge's: a point there has that edge as its nearest, at distance 0, exactly what the
        polygon tree answers (built once, see :func:`_label_edge_cells`)."""
        if self._edge_cell_index is None:
            surf = self.surface  # outside the lock: building the surface takes it too
            with self._lock:
                if self._edge_cell_index is None:
                    self._edge_cell_index = self._build_or_load_edge_cells(surf)
        return self._edge_cell_index

    def _build_or_load_edge_cells(self, surf: _Surface) -> tuple[np.ndarray, np.ndarray]:
        key = self._content_key
        cdir = cache_dir() if key else None
        f = _cache_file(cdir, "roadedgecells", key) if cdir is not None else None
        ny, nx = surf.raster_shape
        if f is not None:
            got = _read_npz(f, "roadedgecells", _EDGE_CELLS_VERSION, key)
            if got is not None:
                try:
                    return _edge_cells_from_disk(got[1], ny * nx, self.n_edges)
                except ValueError as err:  # inconsistent content: rebuild
                    _warn_rebuild(f, err)
        is_lane = surf.piece_lane >= 0
        edge = np.full(len(surf.polys), -1, np.int64)
        edge[is_lane] = self.lane_edge[surf.piece_lane[is_lane]]
        m = edge >= 0
        cells = _label_edge_cells(surf.polys[m], edge[m], surf.origin, surf.cell, (ny, nx))
        if f is not None:
            header = {"kind": "roadedgecells", "format": _DISK_FORMAT,
                      "version": _EDGE_CELLS_VERSION, "key": key}
            _write_npz(f, header, {"lin": cells[0], "edge": cells[1]})
        return cells

    def _lane_polygon_tree(self, include_internal: bool):
        surf = self.surface
        if self._lane_tree is None:
            with self._lock:
                if self._lane_tree is None:
                    is_lane = surf.piece_lane >= 0
                    normal = is_lane.copy()
                    normal[is_lane] = self.lane_edge[surf.piece_lane[is_lane]] >= 0
                    trees = {}
                    for key, m in (("normal", normal), ("all", is_lane)):
                        trees[key] = (shapely.STRtree(surf.polys[m]), surf.piece_lane[m])
                    self._lane_tree = trees  # type: ignore[assignment]
        return self._lane_tree["all" if include_internal else "normal"]  # type: ignore[index]

    # ------------------------------------------------------------------ routes
    def _connector(self, a: int, b: int) -> np.ndarray | None:
        """Shape of the internal lane(s) used from edge ``a`` to edge ``b``, most central."""
        m = np.flatnonzero((self.conn_from_edge == a) & (self.conn_to_edge == b)
                           & (self.conn_via >= 0))
        if len(m) == 0:
            return None
        off = (np.abs(self.conn_from_lane[m] - (self.edge_num_lanes[a] - 1) / 2)
               + np.abs(self.conn_to_lane[m] - (self.edge_num_lanes[b] - 1) / 2))
        shape = self.lane_shape[int(self.conn_via[m[np.argmin(off)]])]
        return shape if len(shape) >= 2 else None

    def route_polyline(self, edges: Sequence[int], ds: float = 1.0,
                       check_connected: bool = True):
        """Centre line of a route, resampled every ``ds`` metres of arc length.

        Consecutive edges are joined across their junction by the shape of the internal
        lane of their most central connection (when the net has internal lanes), with
        straight segments closing the small gaps; route points on the junction belong to
        the edge being entered, and the width there is interpolated between the two edges.

        Args:
            edges: [R] edge indices in driving order.
            ds: resampling step (m).
            check_connected: raise when consecutive edges have no connection.

        Returns:
            ``xy [M, 2] f32, width [M] f32, edge [M] int32, s [M] f32``: points at arc
            length ``s = 0, ds, 2 ds, ...`` plus the route's end point (so the last spacing
            may be shorter than ``ds``).
        """
        edges = [int(e) for e in edges]
        if not edges:
            raise ValueError("route_polyline: empty route")
        if ds <= 0:
            raise ValueError(f"route_polyline: ds must be > 0, got {ds}")
        bad = [e for e in edges if not 0 <= e < self.n_edges]
        if bad:
            raise ValueError(f"route_polyline: edge indices out of range 0..{self.n_edges - 1}: "
                             f"{bad[:5]}")
        pts, wid, eid = [], [], []
        for i, e in enumerate(edges):
            if i > 0:
                a = edges[i - 1]
                if check_connected and not self.is_connected(a, e):
                    raise ValueError(f"{self.path}: route edges {self.edge_ids[a]!r} -> "
                                     f"{self.edge_ids[e]!r} (positions {i - 1}, {i}) are not "
                                     "connected")
                conn = self._connector(a, e)
                if conn is not None:
                    t = _arc_fraction(np.concatenate([pts[-1][-1:], conn,
                                                      self.edge_shape[e][:1]]))[1:-1]
                    pts.append(conn)
                    wid.append(self.edge_width[a] + t * (self.edge_width[e] - self.edge_width[a]))
                    eid.append(np.full(len(conn), e, np.int32))
            shape = self.edge_shape[e]
            pts.append(shape)
            wid.append(np.full(len(shape), self.edge_width[e], np.float64))
            eid.append(np.full(len(shape), e, np.int32))
        xy = np.concatenate(pts)
        w = np.concatenate(wid)
        ed = np.concatenate(eid)
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])  # drop repeated vertices
        xy, w, ed = xy[keep], w[keep], ed[keep]
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        total = cum[-1]
        s = np.arange(0.0, total + 1e-9, ds)
        if total - s[-1] > 1e-3 * ds:
            s = np.append(s, total)
        x = np.interp(s, cum, xy[:, 0])
        y = np.interp(s, cum, xy[:, 1])
        width = np.interp(s, cum, w)
        vi = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 1)
        nxt = np.minimum(vi + 1, len(cum) - 1)
        # a segment between two edges' vertices (junction gap) belongs to the entered edge
        edge = np.where(s > cum[vi], ed[nxt], ed[vi])
        return (np.stack([x, y], axis=1).astype(np.float32), width.astype(np.float32),
                edge.astype(np.int32), s.astype(np.float32))

    # ------------------------------------------------------------------ areas
    def area_mask(self, edge_ids: Iterable[str] | None = None,
                  bbox: tuple[float, float, float, float] | None = None) -> np.ndarray:
        """[E] bool: edges in ``edge_ids`` (all when None) whose centre line lies entirely in
        ``bbox = (xmin, ymin, xmax, ymax)`` (no constraint when None)."""
        mask = np.ones(self.n_edges, bool)
        if edge_ids is not None:
            ids = list(edge_ids)
            unknown = [e for e in ids if e not in self.edge_index]
            if unknown:
                raise ValueError(f"{self.path}: {len(unknown)} unknown edge ids, e.g. "
                                 f"{unknown[:5]}")
            mask = np.zeros(self.n_edges, bool)
            mask[[self.edge_index[e] for e in ids]] = True
        if bbox is not None:
            xmin, ymin, xmax, ymax = bbox
            inb = np.array([bool(np.all((s[:, 0] >= xmin) & (s[:, 0] <= xmax)
                                        & (s[:, 1] >= ymin) & (s[:, 1] <= ymax)))
                            for s in self.edge_shape], dtype=bool)
            mask &= inb
        return mask


def load_evaluation_edges(path: str | Path) -> list[str]:
    """Edge ids of an evaluation-area file: ``edge_id<TAB>lane_length_m`` lines, ``#`` comments."""
    return list(load_evaluation_edge_lengths(path))


def load_evaluation_edge_lengths(path: str | Path) -> dict[str, float]:
    """Like :func:`load_evaluation_edges`, with each edge's listed lane length (m)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"evaluation edge file not found: {p}")
    out: dict[str, float] = {}
    for n, line in enumerate(p.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) > 2:
            raise ValueError(f"{p}:{n}: expected 'edge_id [lane_length_m]', got {line!r}")
        try:
            out[parts[0]] = float(parts[1]) if len(parts) == 2 else float("nan")
        except ValueError as err:
            raise ValueError(f"{p}:{n}: lane length is not a number: {parts[1]!r}") from err
    return out
