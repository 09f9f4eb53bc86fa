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
    return save_figure(fig, out)


def plot_fix(graph: CityGraph, fix, out: str | Path, *, truth_xy: np.ndarray | None = None,
             radius_m: float = 90.0, title: str | None = None, dpi: int = 120) -> Path:
    """One localisation on its map: roads and nodes within ``radius_m`` of the fix (or of the truth when the fix
    failed), the stage-1 candidate junctions (red rings), the edges stage 2 tried (thick, green for the chosen one),
    the estimate (a blue arrow along its yaw) and, when known, the truth (a black cross). Returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    out = Path(out)
    centre = fix.position[:2] if fix.success else (truth_xy if truth_xy is not None else graph.xy.mean(axis=0))
    lo, hi = centre - radius_m, centre + radius_m
    fig, ax = plt.subplots(figsize=(6.0, 6.0), dpi=dpi)
    ax.add_collection(LineCollection([e.shape_xy for e in graph.edges], colors="0.7", linewidths=0.8, zorder=1))
    tried = [e.edge for e in fix.estimates if e.edge >= 0]
    if tried:
        ax.add_collection(LineCollection([graph.edges[k].shape_xy for k in tried], colors="tab:olive",
                                         linewidths=3, alpha=0.5, zorder=2, label="edges tried"))
    if fix.edge is not None:
        ax.plot(*graph.edges[fix.edge].shape_xy.T, color="tab:green", lw=3.5, zorder=3, label="chosen edge")
    xy = graph.xy
    inside = np.all((xy >= lo) & (xy <= hi), axis=1)
    ax.scatter(*xy[inside & ~graph.is_primary].T, s=6, c="tab:blue", linewidths=0, zorder=4)
    ax.scatter(*xy[inside & graph.is_primary].T, s=24, c="tab:orange", linewidths=0, zorder=4)
    if fix.candidates:
        cxy = xy[[c.node for c in fix.candidates]]
        ax.scatter(*cxy.T, s=160, facecolors="none", edgecolors="tab:red", linewidths=1.5, zorder=5,
                   label=f"stage-1 candidates ({len(fix.candidates)})")
    if fix.success:
        yaw = np.radians(fix.yaw_deg) if np.isfinite(fix.yaw_deg) else 0.0
        ax.annotate("", xy=centre + 12 * np.array([np.sin(yaw), np.cos(yaw)]), xytext=centre,
                    arrowprops=dict(arrowstyle="->", color="tab:blue", lw=2), zorder=7)
        ax.scatter(*centre, s=40, c="tab:blue", zorder=7, label=f"estimate (conf {fix.confidence:.2f})")
    if truth_xy is not None:
        ax.scatter(*truth_xy[:2], marker="x", s=70, c="k", zorder=8, label="truth")
    ax.set_aspect("equal")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    err = f", error {np.linalg.norm(fix.position[:2] - truth_xy[:2]):.2f} m" if fix.success and truth_xy is not None \
        else ""
    ax.set_title(title or (f"{fix.query_id}: " + ("fix" + err if fix.success else f"failed: {fix.reason[:60]}")),
                 fontsize=9)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=7)
    return save_figure(fig, out)


def plot_track(graph: CityGraph, fixes, out: str | Path, *, truth_xy: np.ndarray | None = None,
               probability: float = 0.9545, margin_m: float = 40.0, title: str | None = None,
               dpi: int = 120) -> Path:
    """A tracked sequence (:mod:`peng_geo.sequential`) on its map: the graph's edges in grey, the track coloured by
    state per frame (blue: fix, orange: predicted / bridged, red crosses: lost), the ``probability`` ellipses of the
    fixed frames, and the truth (a black line) when ``truth_xy`` (N, 2+) is given. Returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from peng_geo.sequential.geojson import ellipse_xy

    out = Path(out)
    pos = np.array([f.position[:2] if f.success and f.position is not None else [np.nan, np.nan] for f in fixes],
                   float).reshape(-1, 2)
    pts = [pos[np.isfinite(pos[:, 0])]]
    if truth_xy is not None:
        pts.append(np.asarray(truth_xy, float)[:, :2])
    pts = np.concatenate(pts) if sum(len(p) for p in pts) else graph.xy
    lo, hi = pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m
    fig, ax = plt.subplots(figsize=(7.0, 7.0), dpi=dpi)
    ax.add_collection(LineCollection([e.shape_xy for e in graph.edges], colors="0.7", linewidths=0.8, zorder=1))
    ok = np.isfinite(pos[:, 0])
    if ok.sum() >= 2:
        ax.plot(*pos[ok].T, color="0.3", lw=0.8, zorder=3)
    if truth_xy is not None:
        ax.plot(*np.asarray(truth_xy, float)[:, :2].T, color="k", lw=1.2, ls="--", zorder=2, label="truth")
    colours = {"fix": "tab:blue", "predicted": "tab:orange"}
    for state, colour in colours.items():
        sel = [k for k, f in enumerate(fixes) if f.tracking == state and ok[k]]
        if sel:
            ax.scatter(*pos[sel].T, s=14, c=colour, zorder=5, label=f"{state} ({len(sel)})")
    lost = [k for k, f in enumerate(fixes) if f.tracking == "lost"]
    if lost:
        ax.scatter([], [], marker="x", c="tab:red", label=f"lost ({len(lost)})")
    for k, f in enumerate(fixes):
        if ok[k] and f.covariance_en is not None:
            ring = ellipse_xy(pos[k], f.covariance_en, probability)
            ax.plot(*ring.T, color=colours.get(f.tracking, "tab:red"), lw=0.6, alpha=0.7, zorder=4)
    ax.set_aspect("equal")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title or f"track of {len(fixes)} frames ({probability:.2%} ellipses)", fontsize=9)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=7)
    return save_figure(fig, out)


def save_figure(fig, out: str | Path) -> Path:
    """Lay out ``fig``, render it in the format of ``out``'s suffix (PNG without one) and write it atomically
    (:func:`peng_geo.fileio.atomic_write_bytes`: a killed run leaves no half image); the figure is closed."""
    import matplotlib.pyplot as plt

    out = Path(out)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format=out.suffix.lstrip(".").lower() or "png")
    plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())
