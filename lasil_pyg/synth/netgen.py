"""Networks of the synthetic generator: ``netgenerate`` grid towns and user nets."""

from __future__ import annotations

import gzip
import re
import subprocess
from pathlib import Path

import numpy as np

from lasil_pyg.roads.geo import GeoReference, synthetic_georeference, write_location
from lasil_pyg.synth.presets import GridSpec

_LOC_RE = re.compile(r"<location\b([^>]*)/>")
_ATTR_RE = re.compile(r'(\w+)="([^"]*)"')


def _letters(i: int) -> str:
    """netgenerate's column names: A..Z, then AA, AB, ... (as in its grid builder)."""
    s = ""
    i += 1
    while i > 0:
        i, r = divmod(i - 1, 26)
        s = chr(65 + r) + s
    return s


def read_location(net: Path) -> dict[str, str]:
    """Attributes of the ``<location>`` element of a (plain or gzip) SUMO net file."""
    raw = net.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    head = raw[:200_000].decode("utf-8", errors="replace")
    m = _LOC_RE.search(head)
    if m is None:
        raise ValueError(f"{net}: no <location> element (not a SUMO net file?)")
    return dict(_ATTR_RE.findall(m.group(1)))


def georeference_of(net: Path) -> GeoReference | None:
    """The net's geo-reference, or None when it has none (``projParameter="!"``)."""
    return GeoReference.from_location(read_location(net), where=str(net))


def install_net(src: Path, dst: Path) -> GeoReference:
    """Copy a user net to ``dst`` (plain XML), giving it a synthetic geo-reference if needed."""
    loc = read_location(src)
    geo = GeoReference.from_location(loc, where=str(src))
    raw = src.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    dst.write_bytes(raw)
    if geo is None:
        bounds = tuple(float(v) for v in loc["convBoundary"].split(","))
        geo = synthetic_georeference(bounds)  # type: ignore[arg-type]
        write_location(dst, dst, geo)
    return geo


def build_grid_town(spec: GridSpec, dst: Path, seed: int, workdir: Path) -> GeoReference:
    """Generate the grid town with netgenerate (lights on all interior junctions).

    Lane numbers are drawn per edge from ``1..spec.max_lanes`` (``--random-lanenumber``,
    seeded); half of the lights get a half-cycle offset so the green waves differ.
    """
    import sumolib

    cols = [_letters(i) for i in range(spec.nx)]
    interior = [f"{cols[i]}{j}" for i in range(1, spec.nx - 1) for j in range(1, spec.ny - 1)]
    rng = np.random.default_rng([seed, 7])
    half = [n for n in interior if rng.random() < 0.5]
    remove = []
    for r in spec.one_way_rows:  # eastbound only: drop westbound edges (and dead stubs)
        remove += [f"{cols[i + 1]}{r}{cols[i]}{r}" for i in range(spec.nx - 1)]
        remove += [f"A{r}left{r}", f"right{r}{cols[-1]}{r}"]
    for c in spec.one_way_cols:  # northbound only: drop southbound edges
        remove += [f"{cols[c]}{j + 1}{cols[c]}{j}" for j in range(spec.ny - 1)]
        remove += [f"{cols[c]}0bottom{c}", f"top{c}{cols[c]}{spec.ny - 1}"]
    tmp = workdir / "grid.net.xml"
    cmd = [
        sumolib.checkBinary("netgenerate"), "--grid",
        "--grid.x-number", str(spec.nx), "--grid.y-number", str(spec.ny),
        "--grid.length", str(spec.length), "--grid.attach-length", str(spec.attach_length),
        "-L", str(spec.max_lanes), "--random-lanenumber", "--seed", str(int(seed)),
        "--default.speed", str(spec.speed), "--no-turnarounds", "true",
        "--tls.set", ",".join(interior), "--tls.cycle.time", str(spec.tls_cycle),
        "--tls.default-type", "static",
        "-o", str(tmp),
    ]
    if half:
        cmd += ["--tls.half-offset", ",".join(half)]
    if remove:
        cmd += ["--remove-edges.explicit", ",".join(remove)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"netgenerate failed ({res.returncode}): {res.stderr.strip()}")
    loc = read_location(tmp)
    bounds = tuple(float(v) for v in loc["convBoundary"].split(","))
    geo = synthetic_georeference(bounds)  # type: ignore[arg-type]
    write_location(tmp, dst, geo)
    # netgenerate's header comment holds the date and temporary paths: drop it so the
    # same seed gives a byte-identical net.
    text = dst.read_text(encoding="utf-8")
    dst.write_text(re.sub(r"<!--.*?-->\s*", "", text, count=1, flags=re.S), encoding="utf-8")
    return geo
