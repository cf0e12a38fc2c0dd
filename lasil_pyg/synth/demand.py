"""Generated demand: random origin/destination trips with pNEUMA's type mix.

Trips start mostly on the edges entering the network from its fringe (dead ends) and end
mostly on edges leaving it (``fringe_share``), the rest on random inner edges. Only
connected origin/destination pairs are drawn (checked once with sumolib's router), so no
trip is dropped for lack of a route; SUMO routes each trip by travel time at departure.
Departures are a Poisson process of ``veh_per_hour``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lasil_pyg.features import VEHICLE_TYPES
from lasil_pyg.synth.drivers import SUMO_TYPE_IDS


def od_candidates(net_file: Path, max_pairs: int = 4000,
                  rng: np.random.Generator | None = None):
    """(origins, destinations, reachable [O, D] bool, is_fringe_o, is_fringe_d) of a net."""
    import sumolib

    net = sumolib.net.readNet(str(net_file))
    edges = [e for e in net.getEdges() if e.getFunction() != "internal"
             and e.allows("passenger") and e.getLength() > 15.0]
    fr_in = {e.getID() for e in edges if not e.getFromNode().getIncoming()
             or len(e.getFromNode().getNeighboringNodes()) == 1}
    fr_out = {e.getID() for e in edges if not e.getToNode().getOutgoing()
              or len(e.getToNode().getNeighboringNodes()) == 1}
    origins = sorted(e.getID() for e in edges if e.getID() not in fr_out)
    dests = sorted(e.getID() for e in edges if e.getID() not in fr_in)
    rng = rng or np.random.default_rng(0)
    if len(origins) * len(dests) > max_pairs:  # keep the reachability check cheap
        k = int(np.sqrt(max_pairs))
        origins = sorted(rng.choice(origins, min(k, len(origins)), replace=False).tolist())
        dests = sorted(rng.choice(dests, min(k, len(dests)), replace=False).tolist())
    reach = np.zeros((len(origins), len(dests)), dtype=bool)
    for i, o in enumerate(origins):
        # one Dijkstra tree per origin: every reachable edge from o
        seen = {o}
        stack = [net.getEdge(o)]
        while stack:
            e = stack.pop()
            for nxt in e.getOutgoing():
                if nxt.getID() not in seen and nxt.getFunction() != "internal":
                    seen.add(nxt.getID())
                    stack.append(nxt)
        reach[i] = [d in seen and d != o for d in dests]
    fo = np.array([o in fr_in for o in origins])
    fd = np.array([d in fr_out for d in dests])
    return origins, dests, reach, fo, fd


def write_trips(path: Path, net_file: Path, rng: np.random.Generator, end_s: float,
                veh_per_hour: float, type_mix: dict[str, float], fringe_share: float) -> dict:
    """Write a SUMO trips file for departures in ``[0, end_s)``; returns a summary dict."""
    origins, dests, reach, fo, fd = od_candidates(net_file, rng=rng)
    if not reach.any():
        raise ValueError(f"{net_file}: no connected origin/destination edge pair")
    n = int(rng.poisson(veh_per_hour * end_s / 3600.0))
    depart = np.sort(rng.uniform(0.0, end_s, n))
    probs = np.array([type_mix.get(t, 0.0) for t in VEHICLE_TYPES], dtype=np.float64)
    if probs.sum() <= 0:
        raise ValueError("type mix has no positive share")
    vtype = rng.choice(len(VEHICLE_TYPES), size=n, p=probs / probs.sum())
    # Pair weights: fringe origins/destinations get fringe_share of the mass (if any exist).
    wo = np.where(fo, fringe_share / max(fo.sum(), 1), (1 - fringe_share) / max((~fo).sum(), 1))
    wd = np.where(fd, fringe_share / max(fd.sum(), 1), (1 - fringe_share) / max((~fd).sum(), 1))
    w = (wo[:, None] * wd[None, :]) * reach
    flat = w.ravel() / w.sum()
    pair = rng.choice(len(flat), size=n, p=flat)
    oi, di = np.divmod(pair, len(dests))
    lines = ["<routes>"]
    for k in range(n):
        o, d = origins[oi[k]], dests[di[k]]
        dpos = "base" if fo[oi[k]] else "random_free"
        lines.append(
            f'    <trip id="v{k}" type="{SUMO_TYPE_IDS[vtype[k]]}" depart="{depart[k]:.2f}" '
            f'from="{o}" to="{d}" departLane="best" departSpeed="max" departPos="{dpos}"/>')
    lines.append("</routes>")
    path.write_text("\n".join(lines) + "\n")
    return {"n_trips": n, "n_origins": len(origins), "n_destinations": len(dests),
            "connected_pairs": int(reach.sum()), "veh_per_hour": veh_per_hour,
            "fringe_share": fringe_share}


_FREE_LANES = {"free", "random", "allowed", "first", "random_free"}


def prepare_routes(src: Path, dst: Path, keep_share: float = 1.0,
                   rng: np.random.Generator | None = None,
                   max_per_hour: float | None = None) -> dict:
    """Copy a SUMO route file to ``dst`` with sound insertion attributes; returns a summary.

    Every ``vehicle`` / ``trip`` / ``flow`` keeps its ``depart``, ``departPos``, route and
    arrival as given; only how it enters is fixed:

    * ``departLane`` ``free``/``random``/``allowed``/``first`` (or none) becomes ``best``:
      a lane from which the route continues. With ``free`` a vehicle inserted near the end
      of an edge on a lane that does not lead to its next edge stops there, waits for a
      lane change that never comes and blocks every later insertion at that point (on the
      Athens demand most vehicles entering some fringe edges were never inserted).
    * a missing ``departSpeed`` becomes ``max`` (the highest speed that is safe at the
      insertion point): the drone-view boundary is crossed moving, not from standstill.

    ``keep_share`` < 1 keeps each ``vehicle`` / ``trip`` with that probability (``rng``,
    seeded by the caller; flows are kept): a thinned copy of recorded demand for networks
    whose simulated junctions pass less traffic than the real ones. ``max_per_hour`` caps
    the kept rate instead of (or besides) a fixed share: the share becomes at most
    ``max_per_hour`` over the file's rate (vehicles and trips per hour between its first
    and last ``depart``), so a denser recording is thinned more. Reads plain or gzipped
    XML; ``src`` is not modified.
    """
    if not 0.0 < keep_share <= 1.0:
        raise ValueError(f"keep_share must be in (0, 1] (got {keep_share})")
    if max_per_hour is not None and not max_per_hour > 0:
        raise ValueError(f"max_per_hour must be positive (got {max_per_hour})")
    import gzip
    import xml.etree.ElementTree as ET

    raw = Path(src).read_bytes()
    if raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    try:
        root = ET.fromstring(raw)
    except ET.ParseError as err:
        raise ValueError(f"{src}: not a readable SUMO route file ({err})") from None
    n = lanes = speeds = dropped = 0
    if max_per_hour is not None:
        departs = []
        for el in root:
            if el.tag in ("vehicle", "trip"):
                try:
                    departs.append(float(el.get("depart", "")))
                except ValueError:
                    pass
        span = max(departs) - min(departs) if len(departs) > 1 else 0.0
        if span > 0:
            keep_share = min(keep_share, max_per_hour * span / 3600.0 / len(departs))
    if keep_share < 1.0:
        rng = rng or np.random.default_rng(0)
        for el in list(root):
            if el.tag in ("vehicle", "trip") and rng.random() >= keep_share:
                root.remove(el)
                dropped += 1
    for el in root.iter():
        if el.tag not in ("vehicle", "trip", "flow"):
            continue
        n += 1
        if el.get("departLane", "first") in _FREE_LANES:
            el.set("departLane", "best")
            lanes += 1
        if el.get("departSpeed") is None:
            el.set("departSpeed", "max")
            speeds += 1
    if n == 0:
        raise ValueError(f"{src}: no <vehicle>, <trip> or <flow> element")
    ET.ElementTree(root).write(dst, encoding="utf-8", xml_declaration=True)
    return {"routes_file": Path(src).name, "n_vehicles": n, "depart_lane_set_best": lanes,
            "depart_speed_set_max": speeds, "keep_share": keep_share, "dropped": dropped}


def read_departures(path: Path) -> dict[str, tuple[float, float, str, str]]:
    """``{vehicle id: (depart s, departPos m, departSpeed, arrivalPos)}`` of the vehicles of
    a route file whose ``depart`` and ``departPos`` are plain numbers (the recorded entry of
    given demand; ``departSpeed`` / ``arrivalPos`` as written, ``""`` when absent).

    The generator uses it to re-insert a vehicle that cannot enter at its recorded entry
    further upstream on its first edge (:func:`lasil_pyg.synth.generator._run_day`) and to
    record by how much it was moved and delayed. Trips with a symbolic ``departPos``
    (``base``, ``random_free``, ...) or flows are not listed.
    """
    import xml.etree.ElementTree as ET

    out: dict[str, tuple[float, float]] = {}
    for _, el in ET.iterparse(str(path), events=("end",)):
        if el.tag in ("vehicle", "trip"):
            try:
                out[el.get("id")] = (float(el.get("depart", "")),
                                     float(el.get("departPos", "")),
                                     el.get("departSpeed", ""), el.get("arrivalPos", ""))
            except ValueError:
                pass
            el.clear()
    return out
