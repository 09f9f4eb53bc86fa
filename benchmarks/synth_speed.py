"""Rendering speed of the synthetic city at default sizes, on one core.

    python -m benchmarks.synth_speed [--preset demo] [--n 8]

Prints the city build time and the seconds per 1664x832 panorama, per 250x250 satellite tile and per 640x480 query
(render + appearance change + JPEG encoding, as the data-set writer does), median over ``--n`` images.
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="demo", choices=["tiny", "demo", "manhattan"])
    ap.add_argument("--n", type=int, default=8, help="images of each kind to time")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)                       # one core, as each data-set worker runs
    from peng_geo.synth.dataset import build_city_for, make_plan, render_task
    t0 = time.perf_counter()
    plan = make_plan(args.preset, args.seed, "realistic", n_queries=args.n)
    model = build_city_for(plan)
    build = time.perf_counter() - t0
    print(f"preset {args.preset}: {plan.graph.num_nodes} nodes, {len(model.layout.buildings)} buildings, "
          f"{len(model.scene_ref.walls)} walls, atlas {model.atlas.nbytes / 2**20:.0f} MiB; city build {build:.1f} s "
          + " ".join(f"({k} {v:.1f})" for k, v in model.timings.items()))
    nodes = np.linspace(0, plan.graph.num_nodes - 1, args.n).astype(int)
    for kind, ids in (("pano", nodes), ("sat", nodes), ("query", range(args.n))):
        times = []
        for i in ids:
            t = time.perf_counter()
            img, q = render_task(plan, model, kind, int(i))
            cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
            times.append(time.perf_counter() - t)
        size = "x".join(map(str, img.shape[1::-1]))
        print(f"{kind:5s} {size:>9s}: {np.median(times):.3f} s per image (median of {len(times)}, "
              f"min {min(times):.3f}, max {max(times):.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
