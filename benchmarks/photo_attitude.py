"""A synthetic photo city's reference photos: their pitch and roll from their vertical lines against the truth, and
what that does to their satellite registration.

    python -m benchmarks.photo_attitude --city DIR [--every 1] [--no-registration]

DIR is a city made by ``peng-geo synth --reference-photos`` (its manifest holds each photo's true pitch and roll and
the stored, noisy ones graph.json gives). Per photo (every ``--every``-th node):

1. the tilt as stored and as ``refine.attitude.photo_attitude`` estimates it (the stored tilt as prior, 2 deg):
   absolute errors in pitch and roll (median, p90, max), the share inside two of the estimate's stated sigmas, the
   seconds per photo;
2. unless ``--no-registration``: ``register_to_tile`` three ways, each against the truth (the true position minus
   the tile centre): ``search`` (the stored tilt, searched +-2 deg: no stated sigma), ``lines`` (the estimated tilt
   with its sigma: the search narrowed to three of them) and ``stored`` (the stored tilt, no search): accepted
   registrations, their median error, how many within 1 m and 0.5 m, seconds per photo.

Prints Markdown tables and writes ``--out FILE`` (JSON) when given.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from peng_geo.evaluate import markdown_table
from peng_geo.fileio import atomic_write_json
from peng_geo.graph.io import load_graph
from peng_geo.imagery import load_image
from peng_geo.refine.attitude import ASSUMED_PRIOR_SIGMA_DEG, photo_attitude, with_line_attitudes
from peng_geo.refine.satellite import PhotoGeometry, SatelliteOptions, register_to_tile
from peng_geo.synth import load_synth_city


def _stats(errors: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(errors)), "p90": float(np.percentile(errors, 90)), "max": float(errors.max())}


def measure(city_dir: Path, every: int = 1, registration: bool = True) -> dict:
    city = load_synth_city(city_dir)
    graph = load_graph(city_dir / "graph.json")
    nodes = city.nodes[::every]
    stored_err, lines_err, sigma, seconds = [], [], [], []
    reg = {way: [] for way in ("search", "lines", "stored")}
    reg_s = {way: 0.0 for way in reg}
    for n in nodes:
        street = load_image(n.image)
        t = time.perf_counter()
        est = photo_attitude(street, graph.cameras[n.index], ASSUMED_PRIOR_SIGMA_DEG)
        seconds.append(time.perf_counter() - t)
        stored_err.append((abs(n.stored_pitch_deg - n.pitch_deg), abs(n.stored_roll_deg - n.roll_deg)))
        lines_err.append((abs(est.pitch_deg - n.pitch_deg), abs(est.roll_deg - n.roll_deg)))
        sigma.append(est.sigma_deg)
        if not registration:
            continue
        tile, truth = load_image(n.satellite), n.pose.center[:2] - n.satellite_centre_xy
        tilted = with_line_attitudes(graph, {n.index: est}).cameras[n.index]
        ways = {"search": (graph.cameras[n.index], SatelliteOptions()),
                "lines": (tilted, SatelliteOptions()),
                "stored": (graph.cameras[n.index], SatelliteOptions(attitude_range_deg=0.0))}
        for way, (camera, opts) in ways.items():
            photo = PhotoGeometry.resolve(camera, street.shape[1::-1], opts)
            t = time.perf_counter()
            r = register_to_tile(street, tile, n.stored_yaw_deg, 2.5, opts, photo)
            reg_s[way] += time.perf_counter() - t
            reg[way].append(float(np.linalg.norm(r.offset_m - truth)) if r.accepted else np.inf)
    stored_err, lines_err, sigma = np.array(stored_err), np.array(lines_err), np.array(sigma)
    out = {"city": str(city_dir), "photos": len(nodes), "seconds_per_photo": float(np.median(seconds)),
           "attitude": {"stored": {"pitch": _stats(stored_err[:, 0]), "roll": _stats(stored_err[:, 1])},
                        "lines": {"pitch": _stats(lines_err[:, 0]), "roll": _stats(lines_err[:, 1])},
                        "within_2_sigma": {"pitch": float(np.mean(lines_err[:, 0] <= 2 * sigma)),
                                           "roll": float(np.mean(lines_err[:, 1] <= 2 * sigma))}}}
    if registration:
        out["registration"] = {}
        for way, errors in reg.items():
            e = np.array(errors)
            ok = e[np.isfinite(e)]
            out["registration"][way] = {"accepted": int(len(ok)), "median_m": float(np.median(ok)) if len(ok) else None,
                                        "within_1m": int(np.sum(e < 1.0)), "within_0_5m": int(np.sum(e < 0.5)),
                                        "seconds_per_photo": reg_s[way] / len(nodes)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--city", type=Path, required=True, help="a city made by peng-geo synth --reference-photos")
    ap.add_argument("--every", type=int, default=1, help="every N-th node (default: all)")
    ap.add_argument("--no-registration", action="store_true", help="only the attitude, not the registrations")
    ap.add_argument("--out", type=Path, default=None, help="write the figures to this JSON file")
    args = ap.parse_args(argv)
    if not (args.city / "manifest.json").is_file():
        ap.error(f"{args.city} holds no manifest.json: give a city made by peng-geo synth --reference-photos")
    r = measure(args.city, max(1, args.every), not args.no_registration)
    rows = [{"tilt": name, **{f"{axis}_{k}": v[axis][k] for axis in ("pitch", "roll")
                              for k in ("median", "p90", "max")}}
            for name, v in (("stored", r["attitude"]["stored"]), ("lines", r["attitude"]["lines"]))]
    cols = [("tilt", "tilt", "")] + [(f"{a} {k} deg", f"{a}_{k}", "{:.3f}") for a in ("pitch", "roll")
                                     for k in ("median", "p90", "max")]
    inside = r["attitude"]["within_2_sigma"]
    print(f"{r['photos']} photos of {r['city']}; lines {r['seconds_per_photo']:.3f} s a photo; inside 2 sigma: pitch "
          f"{100 * inside['pitch']:.0f} %, roll {100 * inside['roll']:.0f} %")
    print(markdown_table(rows, cols))
    if "registration" in r:
        print()
        rows = [{"way": way, **v} for way, v in r["registration"].items()]
        print(markdown_table(rows, [("registration", "way", ""), ("accepted", "accepted", ""),
                                    ("median m", "median_m", "{:.2f}"), ("< 1 m", "within_1m", ""),
                                    ("< 0.5 m", "within_0_5m", ""), ("s/photo", "seconds_per_photo", "{:.2f}")]))
    if args.out is not None:
        atomic_write_json(args.out, r, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
