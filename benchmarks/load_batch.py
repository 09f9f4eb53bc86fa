"""A long batch with poisoned queries: does it complete, does every bad query fail with its reason, are the good
answers those of single runs, and does memory stay bounded? (Issue 22: one 20000x20000 PNG used to kill a batch.)

    python -m benchmarks.load_batch                          # 1,000 queries on the tiny city, 10 % poisoned
    python -m benchmarks.load_batch --queries 200 --city runs/tiny --store runs/tiny/refstore

Without ``--city`` the tiny synthetic city (seed 0, realistic) and its reference store are made once under
``--workdir`` (default runs/load-batch). The batch repeats the city's own 12 queries; every ``--poison-every``-th one
(default 10th, so 10 %) is replaced by a poisoned query, cycling through the kinds of :data:`POISON_KINDS`: a real
20000x20000 PNG of 1.2 MB (a decompression bomb: 1.2 GB of RGB once decoded), a 1x1 image, a truncated JPEG, a
truncated PNG, a JPEG with data missing from its middle, a text file named .jpg, and a file that does not exist.
Each keeps a real query's camera and heading, so only its image is bad.

The batch runs in a child process (``PEnG.localise_batch``), so that its peak resident memory (``VmHWM``, the
process's high-water mark since exec; not ``ru_maxrss``, which Linux carries over from the spawning parent) is the
batch's alone; the child then localises each distinct good query once more with a second,
fresh pipeline and compares. Prints completed / failed counts, each kind's reason, the peak RSS, RSS along the
batch, and the wall time.
"""
from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path
from typing import Any

# What each poisoned query is, and the words its failed result must contain.
POISON_KINDS: dict[str, str] = {
    "bomb": "too large: 20000x20000 px = 400.0 MP",
    "one-pixel": "too small: 1x1 px",
    "truncated-jpeg": "corrupt (truncated)",
    "truncated-png": "corrupt (truncated)",
    "holed-jpeg": "corrupt: damaged or missing JPEG data",
    "not-an-image": "not an image format",
    "missing": "does not exist",
}


# ------------------------------------------------------------------------------------------------ poisoned files
def _png_chunk(ctype: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + ctype + data + struct.pack(">I", zlib.crc32(ctype + data))


def write_png_bomb(path: str | Path, width: int = 20000, height: int = 20000,
                   colour: tuple[int, int, int] = (90, 120, 150), rows_per_block: int = 100) -> int:
    """Write a real, valid ``width`` x ``height`` 8-bit RGB PNG of one colour; returns its size in bytes (about
    1.2 MB for 20000 x 20000, whose pixels take 1.2 GB decoded).

    Deflating 1.2 GB would take seconds, so one block of ``rows_per_block`` identical rows is deflated once and
    ended with a full flush, which empties the compressor's window: the next block's deflate output is then the same
    bytes, and the stream is that output repeated, closed by an empty final block and the Adler-32 of all rows.
    """
    row = b"\x00" + bytes(colour) * width                       # filter type 0 ("none") then the pixels
    block = row * rows_per_block
    repeats, rest = divmod(height, rows_per_block)
    if repeats == 0:                                            # fewer rows than a block: deflate them plainly
        stream = zlib.compress(row * rest, 9)
    else:
        deflate = zlib.compressobj(9)
        first = deflate.compress(block) + deflate.flush(zlib.Z_FULL_FLUSH)    # carries the 2-byte zlib header
        again = deflate.compress(block) + deflate.flush(zlib.Z_FULL_FLUSH)
        tail = deflate.compress(row * rest) + deflate.flush(zlib.Z_FULL_FLUSH) if rest else b""
        adler = 1
        for _ in range(repeats):
            adler = zlib.adler32(block, adler)
        if rest:
            adler = zlib.adler32(row * rest, adler)
        stream = first + again * (repeats - 1) + tail + b"\x03\x00" + struct.pack(">I", adler)
    data = (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + _png_chunk(b"IDAT", stream) + _png_chunk(b"IEND", b""))
    Path(path).write_bytes(data)
    return len(data)


def make_poison(folder: str | Path, good_jpeg: str | Path) -> dict[str, Path]:
    """One file per kind of :data:`POISON_KINDS` in ``folder``, the damaged ones made from ``good_jpeg`` (a real
    query); returns kind -> path ("missing" names a file that is not there)."""
    import cv2
    import numpy as np

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    jpeg = Path(good_jpeg).read_bytes()
    png = cv2.imencode(".png", cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR))[1].tobytes()
    paths = {kind: folder / name for kind, name in (
        ("bomb", "bomb-20000x20000.png"), ("one-pixel", "one-pixel.png"), ("truncated-jpeg", "truncated.jpg"),
        ("truncated-png", "truncated.png"), ("holed-jpeg", "holed.jpg"), ("not-an-image", "notes.jpg"),
        ("missing", "missing.jpg"))}
    write_png_bomb(paths["bomb"])
    cv2.imwrite(str(paths["one-pixel"]), np.full((1, 1, 3), 127, np.uint8))
    paths["truncated-jpeg"].write_bytes(jpeg[:len(jpeg) * 2 // 3])        # a download cut short
    paths["truncated-png"].write_bytes(png[:len(png) * 2 // 3])
    paths["holed-jpeg"].write_bytes(jpeg[:len(jpeg) // 2] + jpeg[len(jpeg) * 3 // 4:])   # a quarter lost inside
    paths["not-an-image"].write_text("these are field notes, not a photograph\n" * 50)
    paths["missing"].unlink(missing_ok=True)
    return paths


def batch_plan(n_queries: int, n_good: int, poison_every: int = 10) -> list[list[Any]]:
    """The batch, as ``["good", k]`` (the city's k-th query) or ``["poison", kind]`` items: every
    ``poison_every``-th item poisoned (the bomb first), the others cycling through the ``n_good`` queries."""
    kinds = list(POISON_KINDS)
    plan: list[list[Any]] = []
    good = poisoned = 0
    for i in range(n_queries):
        if poison_every > 0 and i % poison_every == poison_every - 1:
            plan.append(["poison", kinds[poisoned % len(kinds)]])
            poisoned += 1
        else:
            plan.append(["good", good % n_good])
            good += 1
    return plan


# ------------------------------------------------------------------------------------------------ the batch (child)
def _rss_mb(field: str = "VmRSS") -> float:
    """This process's resident memory (``VmRSS``) or its peak (``VmHWM``) in MB, from /proc (NaN elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _result(fix: Any) -> dict[str, Any]:
    return {"id": fix.query_id, "success": bool(fix.success), "reason": fix.reason,
            "lat": fix.lat, "lon": fix.lon, "yaw_deg": fix.yaw_deg, "edge": fix.edge,
            "position": None if fix.position is None else [float(v) for v in fix.position]}


def _same_answer(a: dict[str, Any], b: dict[str, Any]) -> bool:
    keys = ("success", "reason", "lat", "lon", "yaw_deg", "edge", "position")
    return all(a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]) for k in keys)   # NaN == NaN here


def run_child(spec_path: str | Path) -> int:
    """The child's work: localise the planned batch, then each distinct good query alone; write the summary."""
    import dataclasses
    import resource

    from peng_geo.evaluate import synth_queries
    from peng_geo.localisation import Query
    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG
    from peng_geo.synth import load_synth_city

    spec = json.loads(Path(spec_path).read_text())
    city = load_synth_city(spec["city"])
    good = synth_queries(city)
    poison = {kind: Path(p) for kind, p in spec["poison"].items()}
    queries, kinds = [], []
    for i, (what, value) in enumerate(spec["plan"]):
        if what == "good":
            q = good[value]
            queries.append(dataclasses.replace(q, id=f"{i:05d}-{q.id}"))
            kinds.append(["good", q.id])
        else:
            q = good[i % len(good)]            # a real query's camera and heading: only the image is bad
            queries.append(Query(poison[value], camera=q.camera, heading_deg=q.heading_deg, id=f"{i:05d}-{value}"))
            kinds.append(["poison", value])
    config = PipelineConfig(retrieval=spec["retrieval"])
    rss_start = _rss_mb()
    t0 = time.perf_counter()
    peng = PEnG(spec["city"], config, store_dir=spec["store"])
    results, rss_along = [], []
    for n, fix in enumerate(peng.localise_batch(queries), start=1):
        results.append(_result(fix))
        if n % max(1, len(queries) // 20) == 0 or n == len(queries):
            rss_along.append([n, round(_rss_mb(), 1)])
    batch_s = time.perf_counter() - t0
    batch_peak = _rss_mb("VmHWM")               # before the single runs add a second pipeline
    # each distinct good query alone, with a second pipeline of its own
    single, identical = {}, 0
    if spec.get("check_single", True):
        alone = PEnG(spec["city"], config, store_dir=spec["store"])
        for q in good:
            if any(k == ["good", q.id] for k in kinds):
                single[q.id] = _result(alone.localise_query(q))
        for (what, qid), r in zip(kinds, results):
            if what == "good":
                identical += _same_answer({**r, "id": ""}, {**single[qid], "id": ""})
    # The peak is VmHWM, this process's own high-water mark since exec. ru_maxrss is kept for reference only: Linux
    # carries the spawning parent's peak into it across exec (vfork + exec), so under pytest it reads pytest's size.
    ru_maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    summary = {"n": len(results), "batch_s": batch_s, "rss_start_mb": rss_start, "rss_along_mb": rss_along,
               "batch_peak_rss_mb": batch_peak if batch_peak == batch_peak else ru_maxrss,
               "peak_rss_mb": _rss_mb("VmHWM"), "ru_maxrss_mb": ru_maxrss, "kinds": kinds, "results": results,
               "single": single, "good_identical_to_single": identical}
    Path(spec["out"]).write_text(json.dumps(summary))
    return 0


def run_batch_subprocess(city: str | Path, store: str | Path, plan: list[list[Any]], poison: dict[str, Path],
                         workdir: str | Path, retrieval: str = "sameview", check_single: bool = True,
                         timeout_s: float | None = None) -> dict[str, Any]:
    """Run :func:`run_child` in a fresh interpreter and return its summary (plus ``wall_s``, the child's whole life,
    imports included). Raises ``RuntimeError`` with the child's stderr when it does not finish."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    spec, out = workdir / "batch-spec.json", workdir / "batch-result.json"
    out.unlink(missing_ok=True)
    spec.write_text(json.dumps({"city": str(city), "store": str(store), "plan": plan, "retrieval": retrieval,
                                "poison": {k: str(v) for k, v in poison.items()}, "out": str(out),
                                "check_single": check_single}))
    root = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")]))}
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "benchmarks.load_batch", "--child", str(spec)], cwd=root, env=env,
                          capture_output=True, text=True, timeout=timeout_s)
    wall = time.perf_counter() - t
    if proc.returncode != 0 or not out.is_file():
        raise RuntimeError(f"the batch child exited {proc.returncode}: {proc.stderr[-3000:]}")
    return {**json.loads(out.read_text()), "wall_s": wall, "returncode": proc.returncode}


# ------------------------------------------------------------------------------------------------ main
def ensure_city(workdir: Path, workers: int) -> tuple[Path, Path]:
    from peng_geo.references.precompute import precompute
    from peng_geo.synth import generate_city

    city, store = workdir / "tiny", workdir / "tiny" / "refstore"
    if not (city / "manifest.json").is_file():
        print(f"making the tiny city in {city} ...", flush=True)
        generate_city(city, preset="tiny", seed=0, difficulty_name="realistic", workers=workers, progress=False)
    if not (store / "report.json").is_file():
        print(f"precomputing its store in {store} ...", flush=True)
        precompute(city, store, workers=workers, progress=False)
    return city, store


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--child"]:
        return run_child(argv[1])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--queries", type=int, default=1000, help="batch length (default 1000)")
    ap.add_argument("--poison-every", type=int, default=10, help="every N-th query poisoned (default 10: 10 %%)")
    ap.add_argument("--city", type=Path, default=None, help="a synthetic city (default: make the tiny one)")
    ap.add_argument("--store", type=Path, default=None, help="its reference store (default CITY/refstore)")
    ap.add_argument("--workdir", type=Path, default=Path("runs/load-batch"))
    ap.add_argument("--retrieval", default="sameview", help="stage-1 back end (default sameview)")
    ap.add_argument("--workers", type=int, default=2, help="processes for making the city (default 2)")
    args = ap.parse_args(argv)
    if args.queries < 1 or args.poison_every < 0 or args.workers < 1:
        ap.error("--queries and --workers must be >= 1, --poison-every >= 0")
    if args.city is None:
        city, store = ensure_city(args.workdir, args.workers)
    else:
        city, store = args.city, args.store or args.city / "refstore"
    from peng_geo.synth import load_synth_city
    good = load_synth_city(city).queries
    poison = make_poison(args.workdir / "poison", good[0].image)
    plan = batch_plan(args.queries, len(good), args.poison_every)
    print(f"batch: {len(plan)} queries on {city} ({sum(p[0] == 'poison' for p in plan)} poisoned), "
          f"retrieval {args.retrieval}; the bomb: {poison['bomb'].stat().st_size / 1e6:.2f} MB on disk", flush=True)
    s = run_batch_subprocess(city, store, plan, poison, args.workdir, args.retrieval)
    results, kinds = s["results"], s["kinds"]
    ok = sum(r["success"] for r in results)
    good_n = sum(k[0] == "good" for k in kinds)
    good_ok = sum(r["success"] for r, k in zip(results, kinds) if k[0] == "good")
    print(f"completed {len(results)} of {len(plan)}: {ok} localised, {len(results) - ok} failed; "
          f"good queries {good_ok} of {good_n} localised, {s['good_identical_to_single']} of {good_n} identical to a "
          "single run")
    for kind, words in POISON_KINDS.items():
        reasons = [r["reason"] for r, k in zip(results, kinds) if k == ["poison", kind]]
        named = sum(words in r for r in reasons)
        sample = reasons[0] if reasons else "(none in this batch)"
        print(f"  {kind:15s} {len(reasons):4d} failed, {named} naming '{words}': {sample}")
    print(f"peak RSS of the batch {s['batch_peak_rss_mb']:.0f} MB (VmHWM; {s['peak_rss_mb']:.0f} MB with the single "
          f"runs' second pipeline), {s['rss_start_mb']:.0f} MB after imports; RSS along the batch (query: MB): "
          + ", ".join(f"{n}: {mb:.0f}" for n, mb in s["rss_along_mb"]))
    print(f"wall: batch {s['batch_s']:.1f} s ({s['batch_s'] / len(results):.3f} s per query), child in all "
          f"{s['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
