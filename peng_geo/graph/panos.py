"""Builder from a panorama graph in the Touchdown / StreetLearn text format.

``nodes.txt``: ``pano_id,yaw_deg,lat,lon`` per line; ``links.txt``: ``from_pano_id,heading_deg,to_pano_id`` per line
(directed). A header line is allowed in either. Links are made undirected (one-way steps become roads), duplicates and
self-loops are removed and counted, tiny components are dropped and counted.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from peng_geo.errors import GraphFormatError, UsageError
from peng_geo.graph.model import CityGraph
from peng_geo.graph.topology import decompose


def _rows(path: Path, n_fields: int, header_first: str):
    """Yield (line_number, fields) of a comma-separated file, checking the field count."""
    if not path.is_file():
        raise GraphFormatError(f"{path}: file not found")
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            fields = [f.strip() for f in line.split(",")]
            if lineno == 1 and fields[0].lower() == header_first:
                continue
            if len(fields) != n_fields:
                raise GraphFormatError(f"{path}:{lineno}: expected {n_fields} comma-separated columns, found "
                                       f"{len(fields)} in {line[:80]!r}")
            yield lineno, fields


def read_nodes(path: Path) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Read nodes.txt -> (ids, yaw (N,), lat (N,), lon (N,)); validates every number and duplicate ids."""
    ids, values, seen = [], [], {}
    for lineno, (pano, yaw, lat, lon) in _rows(path, 4, "pano_id"):
        try:
            y, la, lo = float(yaw), float(lat), float(lon)
        except ValueError:
            raise GraphFormatError(f"{path}:{lineno}: yaw, lat and lon must be numbers, got {yaw!r}, {lat!r}, "
                                   f"{lon!r}") from None
        if not (math.isfinite(y) and math.isfinite(la) and math.isfinite(lo)) or abs(la) > 90 or abs(lo) > 180:
            raise GraphFormatError(f"{path}:{lineno}: node {pano!r} has invalid yaw/lat/lon ({y}, {la}, {lo}); "
                                   "they must be finite, |lat| <= 90, |lon| <= 180")
        if pano in seen:
            raise GraphFormatError(f"{path}:{lineno}: duplicate pano id {pano!r} (first on line {seen[pano]})")
        seen[pano] = lineno
        ids.append(pano)
        values.append((y, la, lo))
    if not ids:
        raise GraphFormatError(f"{path}: no nodes (the file is empty)")
    arr = np.array(values)
    return ids, arr[:, 0], arr[:, 1], arr[:, 2]


def read_links(path: Path, index_of: dict[str, int], on_dangling: str = "error") -> tuple[np.ndarray, int]:
    """Read links.txt -> (links (M, 2) node indices, number of dangling links dropped).

    A dangling link names a pano that nodes.txt lacks: an error by default (the two files disagree, which usually
    means they come from different releases); ``on_dangling="drop"`` drops and counts them instead.
    """
    if on_dangling not in ("error", "drop"):
        raise UsageError(f"{{name}} must be 'error' or 'drop', got {on_dangling!r}", argument="on_dangling")
    links, dangling = [], 0
    for lineno, (a, heading, b) in _rows(path, 3, "from_pano_id"):
        try:
            float(heading)
        except ValueError:
            raise GraphFormatError(f"{path}:{lineno}: heading must be a number, got {heading!r}") from None
        ia, ib = index_of.get(a), index_of.get(b)
        if ia is None or ib is None:
            if on_dangling == "error":
                missing = a if ia is None else b
                raise GraphFormatError(f"{path}:{lineno}: link {a} -> {b} names pano {missing!r}, which is not in "
                                       "nodes.txt (pass on_dangling='drop' / --drop-dangling to skip such links)")
            dangling += 1
            continue
        links.append((ia, ib))
    return np.array(links, dtype=np.int64).reshape(-1, 2), dangling


def build_from_panos(folder: str | Path, *, min_component_size: int = 10, on_dangling: str = "error",
                     street_image_pattern: str | None = None) -> CityGraph:
    """Build a CityGraph from ``folder/nodes.txt`` and ``folder/links.txt``.

    Primary nodes are panoramas of degree != 2, secondary the degree-2 chains between. ``street_image_pattern``
    (e.g. ``"panos/{id}.jpg"``) sets each node's street image reference. Cleaning counts are kept in
    ``graph.metadata["build"]``.
    """
    folder = Path(folder)
    ids, yaw, lat, lon = read_nodes(folder / "nodes.txt")
    links, dangling = read_links(folder / "links.txt", {p: i for i, p in enumerate(ids)}, on_dangling)
    dec = decompose(len(ids), links, min_component_size=min_component_size)
    keep = dec.kept_nodes
    new_index = np.full(len(ids), -1, dtype=int)
    new_index[keep] = np.arange(len(keep))
    chains = [new_index[c].tolist() for c in dec.chains]
    kept_ids = [ids[i] for i in keep]
    street = [street_image_pattern.format(id=p) for p in kept_ids] if street_image_pattern else None
    return CityGraph.from_chains(
        node_ids=kept_ids, lat=lat[keep], lon=lon[keep], yaw_deg=yaw[keep], chains=chains, street_images=street,
        metadata={"source": "panos", "path": str(folder),
                  "build": {**dec.report(), "dangling_links_dropped": dangling, "links_read": int(len(links)),
                            "min_component_size": min_component_size}})
