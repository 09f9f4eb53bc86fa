"""Figures a user looks at. Matplotlib with the Agg back end (no display needed); every function writes a file."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from peng_geo.fileio import atomic_write_bytes
from peng_geo.graph.model import CityGraph


def plot_graph(graph: CityGraph, out: str | Path, *, title: str | None = None, dpi: int = 150,
               bbox: tuple[float, float, float, float] | None = None) -> Path:
    """Draw a city graph as the paper's Figure 2 does: roads (edge polylines) in grey, secondary nodes in blue,
    primary nodes in orange, in the local frame (x east, y north, metres, equal aspect); ``bbox`` = (min_x, min_y,
    max_x, max_y) zooms in. Returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    out = Path(out)
    xy = graph.xy
    lo, hi = (xy.min(axis=0), xy.max(axis=0)) if bbox is None else (np.array(bbox[:2]), np.array(bbox[2:]))
    inside = np.all((xy >= lo) & (xy <= hi), axis=1)
    span = np.maximum(hi - lo, 1.0)
    aspect = float(np.clip(span[1] / span[0], 0.4, 2.5))        # figure shaped like the area drawn
    fig, ax = plt.subplots(figsize=(8.0, 8.0 * aspect) if aspect <= 1 else (8.0 / aspect + 1.0, 8.0), dpi=dpi)
    ax.add_collection(LineCollection([e.shape_xy for e in graph.edges], colors="0.6", linewidths=0.6, zorder=1))
    sec = graph.secondary_indices()
    sec = sec[inside[sec]]
    size = float(np.clip(2000.0 / max(len(sec), 1), 0.3, 6.0))  # keep dense cities readable
    ax.scatter(xy[sec, 0], xy[sec, 1], s=size, c="tab:blue", linewidths=0, label=f"secondary ({len(sec)})", zorder=2)
    prim = graph.primary_indices()
    prim = prim[inside[prim]]
    ax.scatter(xy[prim, 0], xy[prim, 1], s=size * 4 + 2, c="tab:orange", linewidths=0,
               label=f"primary ({len(prim)})", zorder=3)
    ax.set_aspect("equal")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    origin = f"origin {graph.frame.lat0:.5f}, {graph.frame.lon0:.5f}"
    ax.set_title(title or f"{graph.metadata.get('source', 'city')} graph: {len(graph.edges)} edges ({origin})",
                 fontsize=9)
    ax.legend(loc="upper right", fontsize=8, markerscale=3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format=out.suffix.lstrip(".").lower() or "png")
    plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())
