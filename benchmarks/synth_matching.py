"""How hard the synthetic city is for SIFT: matches between each query and the crops of its two neighbouring
reference panoramas (at the query's yaw and FOV, as stage 2 would cut them), checked against exact ground truth.

    python -m benchmarks.synth_matching [--preset tiny] [--queries 12] [--difficulty easy realistic hard]

A match is correct when the query keypoint, lifted with the rendered depth and projected into the reference crop
with the true poses, lands within 3 px of its match (see ``peng_geo.synth.realism``). Prints per difficulty the mean
number of ratio-test matches, of correct ones and the correct ratio, for the nearer and the farther reference.
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np


def _neighbours(graph, edge: int, along: float) -> list[tuple[int, float]]:
    """The nodes just before and after ``along`` on the edge, nearest first: (node, distance along the edge)."""
    e = graph.edges[edge]
    chain = [e.u, *e.secondary, e.v]
    offs = [0.0, *e.offsets_m, e.length_m]
    k = int(np.searchsorted(offs, along))
    pair = [(chain[k - 1], along - offs[k - 1]), (chain[k], offs[k] - along)]
    return sorted(pair, key=lambda p: p[1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny", choices=["tiny", "demo", "manhattan"])
    ap.add_argument("--queries", type=int, default=12)
    ap.add_argument("--fov", type=float, default=90.0)
    ap.add_argument("--difficulty", nargs="+", default=["easy", "realistic", "hard"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from peng_geo.imagery import camera_rotation, perspective_crop
    from peng_geo.synth.dataset import EXCLUDE_VEHICLES_M, build_city_for, make_plan, render_task
    from peng_geo.synth.realism import match_stats
    from peng_geo.synth.render import render_panorama, render_perspective
    from solvers import Pose
    panos: dict[int, np.ndarray] = {}
    print(f"preset {args.preset}, {args.queries} queries, FOV {args.fov:.0f}, SIFT 4000 + ratio 0.8, correct = "
          "reprojection < 3 px")
    print(f"{'difficulty':10s} {'reference':9s} {'matches':>8s} {'correct':>8s} {'ratio':>6s} {'median ratio':>12s}")
    for diff in args.difficulty:
        plan = make_plan(args.preset, args.seed, diff, args.fov, n_queries=args.queries)
        model = build_city_for(plan)
        g = plan.graph
        rows = {"near": [], "far": []}
        for k, q in enumerate(plan.queries):
            img, quality = render_task(plan, model, "query", k)
            ok, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1]
            depth = render_perspective(model.scene_query, plan.query_camera, q.xy, q.yaw_deg, with_depth=True,
                                       exclude_vehicles_within_m=EXCLUDE_VEHICLES_M).depth
            qpose = Pose.from_center(camera_rotation(q.yaw_deg), np.array([*q.xy, 2.5]))
            for label, (node, _) in zip(("near", "far"), _neighbours(g, q.edge, q.along_m)):
                if node not in panos:   # panoramas do not depend on the difficulty: render each once
                    panos[node] = render_panorama(model.scene_ref, g.xy[node], float(g.yaw_deg[node])).image
                crop = perspective_crop(panos[node], float(g.yaw_deg[node]), args.fov, q.yaw_deg,
                                        size=plan.query_camera.size)
                rpose = Pose.from_center(crop.pose.R, np.array([*g.xy[node], 2.5]))
                st = match_stats(img, depth, plan.query_camera, qpose, crop.image, crop.camera, rpose)
                rows[label].append((st.matches, st.correct, st.ratio))
        for label, r in rows.items():
            a = np.array(r, float)
            print(f"{diff:10s} {label:9s} {a[:, 0].mean():8.1f} {a[:, 1].mean():8.1f} "
                  f"{a[:, 1].sum() / max(a[:, 0].sum(), 1):6.2f} {np.median(a[:, 2]):12.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
