"""Time and peak memory of building city graphs from the real data sets.

    python -m benchmarks.graph_build [--data-root ../shared/data]

Prints, for each source present, the build time, the peak resident memory of a fresh process doing only that
build, and the graph statistics beside the paper's figures for StreetLearn Manhattan.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

PAPER = {"n_primary": 2622, "n_secondary": 50667, "median_primary_spacing_m": 116.0,
         "median_secondary_spacing_m": 9.83}

_CHILD = """
import json, resource, sys, time
from pathlib import Path
kind, path = sys.argv[1], Path(sys.argv[2])
t0 = time.perf_counter()
if kind == "panos":
    from peng_geo.graph import build_from_panos as build
elif kind == "osm":
    from peng_geo.graph.osm import build_from_osm as build
graph = build(path)
elapsed = time.perf_counter() - t0
peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
print(json.dumps({"seconds": elapsed, "peak_rss_mb": peak_mb, "stats": graph.stats()}))
"""


def measure(kind: str, path: Path) -> dict:
    """Run one build in a fresh interpreter so that peak memory is the build's own (imports included)."""
    out = subprocess.run([sys.executable, "-c", _CHILD, kind, str(path)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default_root = Path(os.environ.get("PENG_GEO_DATA", Path(__file__).resolve().parents[1].parent / "shared/data"))
    parser.add_argument("--data-root", type=Path, default=default_root)
    args = parser.parse_args()
    sources = [("panos", args.data_root / "manhattan-touchdown"), ("osm", args.data_root / "osm/berlin-siegessaeule.osm.gz")]
    for kind, path in sources:
        if not path.exists():
            print(f"{kind}: {path} absent, skipped")
            continue
        r = measure(kind, path)
        s = r["stats"]
        print(f"{kind} {path.name}: {r['seconds']:.2f} s, peak RSS {r['peak_rss_mb']:.0f} MB (whole process)")
        for key in ("n_primary", "n_secondary", "n_edges", "median_primary_spacing_m", "median_secondary_spacing_m",
                    "total_road_km", "area_km2"):
            paper = f"   (paper, StreetLearn Manhattan: {PAPER[key]})" if kind == "panos" and key in PAPER else ""
            value = s[key]
            print(f"  {key:<28} {value:.2f}{paper}" if isinstance(value, float) else f"  {key:<28} {value}{paper}")


if __name__ == "__main__":
    main()
