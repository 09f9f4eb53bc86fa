"""A synthetic Manhattan-like grid city graph, for tests and the synthetic city."""
from __future__ import annotations

import numpy as np

from peng_geo.errors import GraphError
from peng_geo.geo import LocalFrame
from peng_geo.graph.model import CityGraph
from peng_geo.graph.resample import resample_polyline


def build_grid_graph(blocks_x: int = 4, blocks_y: int = 3, block_size_m: float | tuple[float, float] = (120.0, 80.0),
                     rotation_deg: float = 29.0, secondary_spacing_m: float = 10.0,
                     origin_latlon: tuple[float, float] = (40.7580, -73.9855)) -> CityGraph:
    """A ``blocks_x`` x ``blocks_y`` grid of blocks, ``block_size_m`` = (along the avenues' cross streets, along the
    avenues), rotated ``rotation_deg`` clockwise from north (Manhattan's street grid is ~29 degrees), centred on
    ``origin_latlon``. Junctions are primary nodes; secondary nodes every ~``secondary_spacing_m`` along each block.

    Node ids: ``J{i}_{j}`` for the junction at column i, row j; ``E{k}S{m}`` for secondary m of edge k.
    """
    if blocks_x < 1 or blocks_y < 1:
        raise GraphError(f"a grid needs at least one block each way, got {blocks_x} x {blocks_y}")
    bw, bh = (block_size_m, block_size_m) if np.isscalar(block_size_m) else block_size_m
    if bw <= 0 or bh <= 0:
        raise GraphError(f"block sizes must be positive, got {block_size_m}")
    frame = LocalFrame(*origin_latlon)
    theta = np.radians(rotation_deg)
    # Grid axes in the local frame: "x" across (east rotated clockwise), "y" along (north rotated clockwise).
    ax_x, ax_y = np.array([np.cos(theta), -np.sin(theta)]), np.array([np.sin(theta), np.cos(theta)])
    centre = np.array([blocks_x * bw, blocks_y * bh]) / 2.0

    def junction_xy(i: int, j: int) -> np.ndarray:
        g = np.array([i * bw, j * bh]) - centre
        return g[0] * ax_x + g[1] * ax_y

    ids, xy = [], []
    junction = {}
    for j in range(blocks_y + 1):
        for i in range(blocks_x + 1):
            junction[i, j] = len(ids)
            ids.append(f"J{i}_{j}")
            xy.append(junction_xy(i, j))
    pairs = [((i, j), (i + 1, j)) for j in range(blocks_y + 1) for i in range(blocks_x)]
    pairs += [((i, j), (i, j + 1)) for i in range(blocks_x + 1) for j in range(blocks_y)]
    chains = []
    for k, (a, b) in enumerate(pairs):
        pts = resample_polyline(np.stack([junction_xy(*a), junction_xy(*b)]), secondary_spacing_m)
        chain = [junction[a]]
        for m, p in enumerate(pts):
            chain.append(len(ids))
            ids.append(f"E{k}S{m}")
            xy.append(p)
        chain.append(junction[b])
        chains.append(chain)
    lat, lon = frame.to_latlon(np.array(xy))
    return CityGraph.from_chains(node_ids=ids, lat=lat, lon=lon, chains=chains, frame=frame,
                                 metadata={"source": "grid", "blocks": [blocks_x, blocks_y],
                                           "block_size_m": [float(bw), float(bh)], "rotation_deg": rotation_deg,
                                           "secondary_spacing_m": secondary_spacing_m})
