"""Peak memory of one large query, with and without the extraction cap (``PipelineConfig.query_max_side_px``).

    python -m benchmarks.query_memory [--city runs/load-batch/tiny] [--sizes 640x480 3072x2048 4000x3000]

A real query of the tiny synthetic city, upscaled to each size (its camera scaled with it), is localised in a fresh
child process per (size, cap) with the ``oracle`` back end; the child prints its peak resident memory (``VmHWM``,
not ``ru_maxrss``, which Linux carries over from the parent) and the position error against the query's truth.
Without ``--city`` the tiny city of ``benchmarks.load_batch`` is used (made there once when absent).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

CHILD = r"""
import json, sys
import cv2, numpy as np
from peng_geo.evaluate import synth_queries
from peng_geo.localise.config import PipelineConfig
from peng_geo.pipeline import PEnG
from peng_geo.synth import load_synth_city

def hwm_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0

city, width, height, cap = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
query = synth_queries(load_synth_city(city), limit=2)[1]
image = cv2.resize(cv2.imread(str(query.image))[:, :, ::-1], (width, height), interpolation=cv2.INTER_CUBIC)
peng = PEnG(city, PipelineConfig(retrieval="oracle", query_max_side_px=None if cap == "none" else int(cap)))
before = hwm_mb()
fix = peng.localise(image, heading=query.heading_deg, camera=query.camera.scaled(width, height), truth=query.truth)
error = float(np.linalg.norm(fix.position - query.truth.position)) if fix.success else None
print(json.dumps({"peak_mb": hwm_mb(), "before_mb": before, "error_m": error, "reason": fix.reason,
                  "downscaled": any(a.startswith("query features") for a in fix.assumed)}))
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--city", type=Path, default=None, help="a synthetic city with its reference store")
    ap.add_argument("--sizes", nargs="+", default=["640x480", "3072x2048", "4000x3000"])
    ap.add_argument("--caps", nargs="+", default=["none", "3072"], help="query_max_side_px values ('none': no cap)")
    args = ap.parse_args(argv)
    city = args.city
    if city is None:
        from benchmarks.load_batch import ensure_city
        city, _ = ensure_city(Path("runs/load-batch"), workers=2)
    print("| size | query_max_side_px | peak RSS MB | error m | downscaled |\n|---|---|---|---|---|")
    for size in args.sizes:
        width, height = (int(v) for v in size.lower().split("x"))
        for cap in args.caps:
            out = subprocess.run([sys.executable, "-c", CHILD, str(city), str(width), str(height), cap],
                                 capture_output=True, text=True, check=True)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            error = "-" if r["error_m"] is None else f"{r['error_m']:.3f}"
            print(f"| {width}x{height} | {cap} | {r['peak_mb']:.0f} | {error} | {r['downscaled']} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
