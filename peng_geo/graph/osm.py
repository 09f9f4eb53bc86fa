"""Builder from an OpenStreetMap road network: OSM XML (plain, gzip or bzip2) streamed, or PBF through pyosmium.

Topology comes from consecutive node pairs of the selected highway ways, made undirected. Junctions (primary nodes)
are OSM nodes of degree != 2 in that road graph, so a way that is split where the road merely continues does not make
a junction, and a dead end is primary. Each chain of OSM nodes between two junctions becomes one edge whose polyline
is the real way geometry (through the OSM shape points); its secondary nodes are new nodes placed every
~``secondary_spacing_m`` along that polyline. The OSM shape points themselves are not nodes of the city graph.

Node ids: ``osm:<node id>`` for junctions; ``osm:<u>-<v>:<k>`` for the k-th secondary node (from u) of the edge from
junction u to junction v (``osm:<u>-<v>.<n>:<k>`` for the n-th further edge joining the same two junctions).

Missing node references ("dangling refs") are normal in real extracts: a way crossing the extract's boundary keeps
all its node references while the nodes outside are cut. The way segments touching such a reference are dropped and
counted in ``graph.metadata["build"]`` rather than failing the build; the rest of the way is kept.
"""
from __future__ import annotations

import bz2
import gzip
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO
from xml.etree import ElementTree as ET

import numpy as np

from peng_geo.errors import GraphFormatError
from peng_geo.geo import LocalFrame
from peng_geo.graph.model import CityGraph, interpolate_polyline, polyline_lengths
from peng_geo.graph.resample import secondary_offsets
from peng_geo.graph.topology import decompose

#: Highway types a car can drive on, the default selection. ``service`` (parking aisles, driveways, alleys) is left
#: out because it multiplies junctions with roads a street-view capture rarely covers; pass
#: ``DRIVABLE | {"service"}`` to keep it. Footways, cycleways, paths, steps and pedestrian streets are not drivable.
DRIVABLE: frozenset[str] = frozenset({
    "motorway", "trunk", "primary", "secondary", "tertiary", "unclassified", "residential", "living_street",
    "motorway_link", "trunk_link", "primary_link", "secondary_link", "tertiary_link", "road",
})

_CONVERT_HINT = "convert it to OSM XML first, e.g. `osmium cat in.osm.pbf -o out.osm.gz`"


@dataclass
class _OsmData:
    """What the two reading passes produce: selected ways and the coordinates of the nodes they use."""

    ways: list[list[int]] = field(default_factory=list)          # node references of each selected way
    coords: dict[int, tuple[float, float]] = field(default_factory=dict)
    counts: Counter = field(default_factory=Counter)             # ways read, per highway type, areas skipped...


# ---------------------------------------------------------------------------------------------- file format detection
def _detect_format(path: Path) -> str:
    """'gzip', 'bzip2', 'pbf' or 'xml' from the file's first bytes (extensions lie: .osm files are often gzipped)."""
    if not path.is_file():
        raise GraphFormatError(f"{path}: OSM file not found")
    with open(path, "rb") as fh:
        head = fh.read(64)
    if not head:
        raise GraphFormatError(f"{path}: the file is empty")
    if head[:2] == b"\x1f\x8b":
        return "gzip"
    if head[:3] == b"BZh":
        return "bzip2"
    # A PBF file starts with a 4-byte length and a BlobHeader whose type string is "OSMHeader".
    if b"OSMHeader" in head[:32]:
        return "pbf"
    if head.lstrip(b"\xef\xbb\xbf \t\r\n").startswith(b"<"):
        return "xml"
    raise GraphFormatError(f"{path}: not an OSM file (expected OSM XML, gzipped or bzip2ed XML, or PBF; the file "
                           f"starts with {head[:16]!r})")


def _opener(path: Path, fmt: str) -> Callable[[], IO[bytes]]:
    return {"gzip": lambda: gzip.open(path, "rb"), "bzip2": lambda: bz2.open(path, "rb"),
            "xml": lambda: open(path, "rb")}[fmt]


# ---------------------------------------------------------------------------------------------- streaming XML
def _iter_osm_elements(path: Path, open_stream: Callable[[], IO[bytes]]) -> Iterator[ET.Element]:
    """Yield each complete top-level element (node, way, relation, ...) of an OSM XML file, then free it.

    Elements are cleared after use and dropped from the root so that memory stays flat on city-sized files.
    Parse errors and truncated or corrupt compression become ``GraphFormatError`` naming the file.
    """
    try:
        with open_stream() as stream:
            root = None
            depth = 0
            for event, elem in ET.iterparse(stream, events=("start", "end")):
                if event == "start":
                    if root is None:
                        root = elem
                        if elem.tag != "osm":
                            raise GraphFormatError(f"{path}: XML root element is <{elem.tag}>, not <osm>: this is "
                                                   "not an OSM XML file")
                    depth += 1
                    continue
                depth -= 1
                if depth == 1:  # a direct child of <osm> is complete
                    yield elem
                    elem.clear()
                    root.clear()
    except ET.ParseError as exc:
        line, col = exc.position
        raise GraphFormatError(f"{path}:{line}:{col}: malformed OSM XML ({exc}); "
                               "the file may be truncated or not XML") from None
    except (EOFError, gzip.BadGzipFile, zlib.error, OSError) as exc:
        raise GraphFormatError(f"{path}: cannot decompress the file ({exc}); it is truncated or corrupt") from None


def _read_ways_xml(path: Path, open_stream: Callable[[], IO[bytes]], highway_types: frozenset[str],
                   data: _OsmData) -> None:
    """First pass: keep the node references of every way whose highway tag is selected."""
    for elem in _iter_osm_elements(path, open_stream):
        if elem.tag != "way":
            continue
        data.counts["ways_read"] += 1
        tags = {t.get("k"): t.get("v") for t in elem.iter("tag")}
        if _select_way(tags, highway_types, data.counts):
            refs = []
            for nd in elem.iter("nd"):
                try:
                    refs.append(int(nd.get("ref")))
                except (TypeError, ValueError):
                    raise GraphFormatError(f"{path}: way {elem.get('id')} has a node reference "
                                           f"{nd.get('ref')!r} that is not an integer id") from None
            data.ways.append(refs)


def _select_way(tags: dict, highway_types: frozenset[str], counts: Counter) -> bool:
    highway = tags.get("highway")
    if highway is None:
        return False
    # A closed highway with area=yes is a square's outline (e.g. a pedestrian plaza), not a road to drive along.
    if tags.get("area") == "yes":
        counts["highway_areas_skipped"] += 1
        return False
    if highway not in highway_types:
        return False
    counts[f"ways:{highway}"] += 1
    return True


def _read_nodes_xml(path: Path, open_stream: Callable[[], IO[bytes]], needed: set[int], data: _OsmData) -> None:
    """Second pass: coordinates of the nodes the selected ways use; stops once all are found."""
    remaining = set(needed)
    for elem in _iter_osm_elements(path, open_stream):
        if elem.tag != "node":
            continue
        node_id = elem.get("id")
        try:
            nid = int(node_id)
        except (TypeError, ValueError):
            raise GraphFormatError(f"{path}: a <node> has id {node_id!r}, not an integer") from None
        if nid not in remaining:
            continue
        data.coords[nid] = _node_latlon(path, nid, elem.get("lat"), elem.get("lon"))
        remaining.discard(nid)
        if not remaining:
            break


def _node_latlon(path: Path, nid: int, lat: str | None, lon: str | None) -> tuple[float, float]:
    try:
        la, lo = float(lat), float(lon)
    except (TypeError, ValueError):
        raise GraphFormatError(f"{path}: node {nid} has lat={lat!r}, lon={lon!r}; both must be numbers") from None
    if not (np.isfinite(la) and np.isfinite(lo)) or abs(la) > 90 or abs(lo) > 180:
        raise GraphFormatError(f"{path}: node {nid} has lat={la}, lon={lo}; they must be finite, |lat| <= 90 and "
                               "|lon| <= 180")
    return la, lo


# ---------------------------------------------------------------------------------------------- PBF through pyosmium
def _read_pbf(path: Path, highway_types: frozenset[str], data: _OsmData) -> None:
    """Both passes over a PBF file with pyosmium (optional dependency: ``pip install osmium``)."""
    try:
        import osmium
    except ImportError:
        raise GraphFormatError(f"{path}: this is an OSM PBF file; reading PBF needs the optional package pyosmium "
                               f"(`pip install osmium`), or {_CONVERT_HINT}") from None
    def source() -> "osmium.io.File":
        return osmium.io.File(str(path), "pbf")  # the format from the magic bytes, not from the extension

    try:
        for way in osmium.FileProcessor(source(), osmium.osm.WAY):
            data.counts["ways_read"] += 1
            if _select_way(dict(way.tags), highway_types, data.counts):
                data.ways.append([n.ref for n in way.nodes])
        needed = {r for refs in data.ways for r in refs}
        for node in osmium.FileProcessor(source(), osmium.osm.NODE):
            if node.id in needed and node.location.valid():
                data.coords[node.id] = _node_latlon(path, node.id, node.location.lat, node.location.lon)
    except RuntimeError as exc:  # libosmium reports format and decompression errors as RuntimeError
        raise GraphFormatError(f"{path}: cannot read the PBF file ({exc}); it is truncated or corrupt") from None


# ---------------------------------------------------------------------------------------------- topology and geometry
def _segments(data: _OsmData, bbox: tuple[float, float, float, float] | None
              ) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Consecutive node pairs of the ways whose both nodes are known (and inside bbox) -> (osm ids (N,) sorted,
    links (M, 2) into them, counts of what was dropped)."""
    known = set(data.coords)
    if bbox is not None:
        min_lat, min_lon, max_lat, max_lon = bbox
        known = {n for n in known
                 if min_lat <= data.coords[n][0] <= max_lat and min_lon <= data.coords[n][1] <= max_lon}
    referenced = {r for refs in data.ways for r in refs}
    pairs, dropped_missing, dropped_bbox = [], 0, 0
    for refs in data.ways:
        for a, b in zip(refs[:-1], refs[1:]):
            if a in known and b in known:
                pairs.append((a, b))
            elif a in data.coords and b in data.coords:
                dropped_bbox += 1
            else:
                dropped_missing += 1
    ids = np.unique(np.asarray(pairs, dtype=np.int64).reshape(-1))
    links = np.searchsorted(ids, np.asarray(pairs, dtype=np.int64).reshape(-1, 2))
    return ids, links, {"dangling_refs": len(referenced - set(data.coords)),
                        "segments_dropped_dangling": dropped_missing, "segments_dropped_bbox": dropped_bbox,
                        "ways_too_short": sum(len(refs) < 2 for refs in data.ways)}


def _secondary_ids(u_id: int, v_id: int, count: int, seen: Counter) -> list[str]:
    """Unique ids for the secondaries of an edge; a further edge between the same junctions gets a ``.n`` suffix."""
    key = f"{u_id}-{v_id}"
    n = seen[key]
    seen[key] += 1
    base = f"osm:{key}" if n == 0 else f"osm:{key}.{n}"
    return [f"{base}:{k}" for k in range(count)]


def _assemble(osm_ids: np.ndarray, lat: np.ndarray, lon: np.ndarray, chains: list[list[int]], spacing_m: float,
              frame: LocalFrame) -> tuple[list[str], np.ndarray, np.ndarray, list[list[int]], list[np.ndarray],
                                          list[np.ndarray]]:
    """Chains over OSM nodes -> city-graph node columns (junctions first, then new secondaries), chains in that
    numbering, each edge's polyline (the OSM way geometry) and the exact offsets of its secondaries along it."""
    xy = frame.to_xy(lat, lon)
    primary_of: dict[int, int] = {}
    for chain in chains:
        for end in (chain[0], chain[-1]):
            primary_of.setdefault(end, len(primary_of))
    n_primary = len(primary_of)
    ids = [""] * n_primary
    for topo, k in primary_of.items():
        ids[k] = f"osm:{osm_ids[topo]}"
    sec_xy: list[np.ndarray] = []
    new_chains, shapes, offsets = [], [], []
    seen: Counter = Counter()
    n_secondary = 0
    for chain in chains:
        if len(chain) == 1:
            new_chains.append([primary_of[chain[0]]])
            continue
        shape = xy[chain]
        offs = secondary_offsets(polyline_lengths(shape)[-1], spacing_m)
        pts = interpolate_polyline(shape, offs).reshape(-1, 2)
        offsets.append(offs)
        first = n_primary + n_secondary
        n_secondary += len(pts)
        ids += _secondary_ids(int(osm_ids[chain[0]]), int(osm_ids[chain[-1]]), len(pts), seen)
        sec_xy.append(pts)
        new_chains.append([primary_of[chain[0]], *range(first, first + len(pts)), primary_of[chain[-1]]])
        shapes.append(shape)
    prim_topo = np.array(sorted(primary_of, key=primary_of.get), dtype=int)
    all_sec = np.concatenate(sec_xy) if sec_xy else np.empty((0, 2))
    s_lat, s_lon = frame.to_latlon(all_sec) if len(all_sec) else (np.empty(0), np.empty(0))
    return (ids, np.concatenate([lat[prim_topo], s_lat]), np.concatenate([lon[prim_topo], s_lon]), new_chains,
            shapes, offsets)


def build_from_osm(path: str | Path, *, secondary_spacing_m: float = 10.0,
                   highway_types: frozenset[str] | set[str] = DRIVABLE, min_component_size: int = 2,
                   bbox: tuple[float, float, float, float] | None = None) -> CityGraph:
    """Build a CityGraph from an OSM road network file.

    Args:
        path: OSM XML, gzipped or bzip2ed XML (detected from the first bytes, whatever the extension), or PBF (needs
            the optional pyosmium package).
        secondary_spacing_m: target spacing of the secondary nodes placed along each edge's way geometry.
        highway_types: the ``highway=*`` values to keep; ways tagged ``area=yes`` are always skipped.
        min_component_size: connected components with fewer OSM nodes (junctions plus shape points) are dropped and
            counted; the default 2 keeps every piece of road.
        bbox: ``(min_lat, min_lon, max_lat, max_lon)``: keep only way segments whose two nodes lie inside.

    Cleaning counts (dangling references, segments dropped, ways per highway type, components dropped...) are in
    ``graph.metadata["build"]``.
    """
    path = Path(path)
    highway_types = frozenset(highway_types)
    if bbox is not None and not (len(bbox) == 4 and bbox[0] < bbox[2] and bbox[1] < bbox[3]):
        raise GraphFormatError(f"bbox must be (min_lat, min_lon, max_lat, max_lon) with min < max, got {bbox}")
    data = _read(path, highway_types)
    osm_ids, links, seg_counts = _segments(data, bbox)
    if len(links) == 0:
        raise GraphFormatError(f"{path}: no road segment left: {len(data.ways)} selected ways, "
                               f"{seg_counts['segments_dropped_dangling']} segments with missing nodes, "
                               f"{seg_counts['segments_dropped_bbox']} outside the bbox",
                               hint="widen bbox" if bbox is not None else None,
                               cli_hint="widen --bbox" if bbox is not None else None)
    lat = np.array([data.coords[i][0] for i in osm_ids.tolist()])
    lon = np.array([data.coords[i][1] for i in osm_ids.tolist()])
    dec = decompose(len(osm_ids), links, min_component_size=min_component_size)
    keep = dec.kept_nodes
    frame = LocalFrame.centred_on(lat[keep], lon[keep])
    ids, g_lat, g_lon, chains, shapes, offsets = _assemble(osm_ids, lat, lon, dec.chains, secondary_spacing_m, frame)
    build = {**dec.report(), **seg_counts, **dict(sorted(data.counts.items())), "osm_nodes_used": int(len(keep)),
             "secondary_spacing_m": secondary_spacing_m, "highway_types": sorted(highway_types),
             "min_component_size": min_component_size, "bbox": list(bbox) if bbox is not None else None}
    return CityGraph.from_chains(node_ids=ids, lat=g_lat, lon=g_lon, chains=chains, shapes_xy=shapes,
                                 offsets_m=offsets, frame=frame,
                                 metadata={"source": "osm", "path": str(path), "build": build})


def _read(path: Path, highway_types: frozenset[str]) -> _OsmData:
    """Run the reading passes for the file's format and check that some selected way was found."""
    fmt = _detect_format(path)
    data = _OsmData()
    if fmt == "pbf":
        _read_pbf(path, highway_types, data)
    else:
        open_stream = _opener(path, fmt)
        _read_ways_xml(path, open_stream, highway_types, data)
        if data.ways:
            _read_nodes_xml(path, open_stream, {r for refs in data.ways for r in refs}, data)
    if not data.ways:
        raise GraphFormatError(f"{path}: no ways with highway in {sorted(highway_types)} among "
                               f"{data.counts['ways_read']} ways read", hint="pass highway_types to select others",
                               cli_hint="add --include-service to keep service roads too, or check that the file "
                               "covers roads")
    return data
