"""The README pictures of the demo city: one panorama, one satellite tile, one query (JPEG, each < 200 KB).

    python -m benchmarks.synth_pictures [--out docs]

Writes ``synth_panorama.jpg`` (the panorama at a demo node, downsized to 1248x624), ``synth_satellite.jpg`` (its
250x250 tile, 0.2 m/px) and ``synth_query.jpg`` (the first realistic-difficulty query, 640x480, 90 deg FOV).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--node", default="E13S5", help="demo node id for the panorama and tile")
    args = ap.parse_args(argv)
    from peng_geo.imagery import save_image
    from peng_geo.synth.dataset import build_city_for, make_plan, render_task
    plan = make_plan("demo", args.seed, "realistic", n_queries=1)
    model = build_city_for(plan)
    i = plan.graph.index_of(args.node)
    pano, _ = render_task(plan, model, "pano", i)
    sat, _ = render_task(plan, model, "sat", i)
    query, q = render_task(plan, model, "query", 0)
    args.out.mkdir(parents=True, exist_ok=True)
    save_image(args.out / "synth_panorama.jpg", cv2.resize(pano, (1248, 624), interpolation=cv2.INTER_AREA), 82)
    save_image(args.out / "synth_satellite.jpg", sat, 90)
    save_image(args.out / "synth_query.jpg", query, q)
    for name in ("synth_panorama.jpg", "synth_satellite.jpg", "synth_query.jpg"):
        print(f"{args.out / name}: {(args.out / name).stat().st_size / 1024:.0f} KB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
