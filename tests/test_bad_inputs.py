"""The bad-input catalogue: every ``peng-geo`` command against the everyday mistakes of a new user.

Each row of ``CASES`` is one command line. For each, the test asserts: the exit code (2 unless the row says
otherwise); exactly one line on stderr, ``peng-geo...: error: ...``, with no traceback; that the line names each of
the row's ``mentions`` (the offending flag, file or value); and that nothing under the test's folders was created,
changed or removed (no partial output, no temp file), and no internal-error traceback file was written.

To add rows for a new command: append ``Case(id, "command line", ("--flag", "file.name"))``. Placeholders in the
command line name inputs built once in :func:`world` (``{graph}`` a valid graph JSON, ``{panos}``, ``{images}``,
``{osm}``, ``{dir}`` an existing empty folder, ``{file}`` an existing text file, ``{new}`` a path that does not
exist yet, ``{unwritable}`` a place no file can be created, ...), or ``{case}``: a fresh folder for this row, which
the row's optional ``setup(case_folder)`` fills first.
"""
from __future__ import annotations

import gzip
import json
import os
import shlex
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import pytest

from peng_geo.cli import main
from peng_geo.graph import build_from_panos
from peng_geo.graph.io import save_graph
from test_graph_builders import ORIGIN, T0, direct, write_geotagged
from test_graph_panos import write_panos


@dataclass(frozen=True)
class Case:
    """One bad command line: ``argv`` (placeholders as in the module docstring), what stderr must name, the exit
    code, and an optional ``setup(case_folder)``."""

    id: str
    argv: str
    mentions: tuple[str, ...]
    code: int = 2
    setup: Callable[[Path], None] | None = None


def _osm_xml(highway: str = "residential") -> str:
    a, b, c = ORIGIN, direct(ORIGIN, 0, 100), direct(ORIGIN, 90, 100)
    nodes = "".join(f'<node id="{i}" lat="{ll[0]:.7f}" lon="{ll[1]:.7f}"/>' for i, ll in ((1, a), (2, b), (3, c)))
    return (f'<?xml version="1.0"?><osm version="0.6">{nodes}<way id="10"><nd ref="1"/><nd ref="2"/><nd ref="3"/>'
            f'<tag k="highway" v="{highway}"/></way></osm>')


def _images(folder: Path, n: int = 3, *, gps: bool = True) -> Path:
    for k in range(n):
        write_geotagged(folder / f"img{k}.jpg", direct(ORIGIN, 0, 10.0 * k) if gps else None,
                        T0 + timedelta(seconds=k), heading=0.0)
    return folder


def _no_time_images(folder: Path) -> Path:
    from PIL import Image
    _images(folder)
    for p in folder.glob("*.jpg"):   # keep GPS, drop every time stamp
        img = Image.open(p)
        exif = img.getexif()
        exif.get_ifd(0x8769).clear()
        img.save(p, exif=exif)
    return folder


def _bad_graph(folder: Path, name: str, edit: Callable[[dict], None]) -> Path:
    doc = json.loads((folder / "graph.json").read_text())
    edit(doc)
    (folder / name).write_text(json.dumps(doc))
    return folder / name


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """The shared inputs of the catalogue, built once (small: a few KB of images)."""
    root = tmp_path_factory.mktemp("world")
    w = {"root": root, "panos": write_panos(root / "panos"), "dir": root / "empty_dir", "file": root / "notes.txt",
         "new": root / "fresh" / "out", "unwritable": Path("/proc/peng-geo-test")}
    w["dir"].mkdir()
    w["file"].write_text("not a graph, not an image\n")
    graph = build_from_panos(w["panos"], min_component_size=3)
    w["graph"] = save_graph(graph, root / "graph.json")
    w["graph_v1str"] = _bad_graph(root, "v1str.json", lambda d: d.update(version="1"))
    w["graph_v9"] = _bad_graph(root, "v9.json", lambda d: d.update(version=9))
    w["graph_schema"] = _bad_graph(root, "schema.json", lambda d: d.update(schema="something/else"))
    (root / "broken.json").write_text('{"schema": "peng-geo/city-graph", ')
    w["graph_broken"] = root / "broken.json"
    w["images"] = _images(root / "images")
    w["nogps"] = _images(root / "nogps", gps=False)
    w["notime"] = _no_time_images(root / "notime")
    w["corrupt"] = root / "corrupt"
    w["corrupt"].mkdir()
    (w["corrupt"] / "garbage.jpg").write_bytes(b"\xff\xd8\xff\xe0 not a jpeg" * 20)
    w["onebad"] = _images(root / "onebad")
    (w["onebad"] / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0 not a jpeg" * 20)
    w["dangling"] = write_panos(root / "dangling", extra_links=[("J", "ghost")])
    w["osm"] = root / "roads.osm.gz"
    w["osm"].write_bytes(gzip.compress(_osm_xml().encode()))
    w["osm_footway"] = root / "footway.osm"
    w["osm_footway"].write_text(_osm_xml("footway"))
    w["pos_nolon"] = root / "pos_nolon.csv"
    w["pos_nolon"].write_text("file,lat\nimg0.jpg,52.5\n")
    w["pos_elsewhere"] = root / "pos_elsewhere.csv"
    w["pos_elsewhere"].write_text("file,lat,lon\nother/x.jpg,52.5,13.4\n")
    w["pos_ok"] = root / "pos_ok.csv"
    w["pos_ok"].write_text("file,lat,lon\nimg0.jpg,52.5,13.4\n")
    w["foreign"] = root / "foreign"
    (w["foreign"] / "panoramas").mkdir(parents=True)
    return w


_BUILD = "graph build --from"
CASES: list[Case] = [
    # ------------------------------------------------------------------ graph build: source and input paths
    Case("build-unknown-kind", f"{_BUILD} shapefile {{panos}} --out {{new}}.json", ("--from", "'shapefile'", "osm")),
    Case("build-panos-missing", f"{_BUILD} panos {{root}}/nope --out {{new}}.json", ("--from panos", "nope")),
    Case("build-panos-is-file", f"{_BUILD} panos {{file}} --out {{new}}.json", ("--from panos", "notes.txt")),
    Case("build-panos-no-nodes-txt", f"{_BUILD} panos {{dir}} --out {{new}}.json", ("empty_dir", "nodes.txt")),
    Case("build-panos-dangling", f"{_BUILD} panos {{dangling}} --out {{new}}.json", ("ghost", "--drop-dangling")),
    Case("build-osm-missing", f"{_BUILD} osm {{root}}/nope.osm --out {{new}}.json", ("--from osm", "nope.osm")),
    Case("build-osm-is-folder", f"{_BUILD} osm {{dir}} --out {{new}}.json", ("--from osm", "empty_dir", "folder")),
    Case("build-osm-not-osm", f"{_BUILD} osm {{file}} --out {{new}}.json", ("notes.txt", "not an OSM file")),
    Case("build-osm-no-roads", f"{_BUILD} osm {{osm_footway}} --out {{new}}.json",
         ("footway.osm", "--include-service")),
    Case("build-osm-bbox-elsewhere", f"{_BUILD} osm {{osm}} --out {{new}}.json --bbox 10 10 11 11",
         ("roads.osm.gz", "widen --bbox")),
    Case("build-images-missing", f"{_BUILD} images {{root}}/nothere --out {{new}}.json",
         ("--from images", "nothere")),
    Case("build-images-no-images", f"{_BUILD} images {{dir}} --out {{new}}.json", ("empty_dir", "no image files")),
    Case("build-images-no-gps", f"{_BUILD} images {{nogps}} --out {{new}}.json",
         ("nogps", "no gps", "--positions FILE")),
    Case("build-images-no-time", f"{_BUILD} images {{notime}} --out {{new}}.json", ("notime", "--order name")),
    Case("build-images-all-corrupt", f"{_BUILD} images {{corrupt}} --out {{new}}.json",
         ("garbage.jpg", "unreadable")),
    Case("build-images-strict", f"{_BUILD} images {{onebad}} --out {{new}}.json --strict", ("bad.jpg", "corrupt")),
    # ------------------------------------------------------------------ graph build: the output
    Case("build-out-is-folder", f"{_BUILD} panos {{panos}} --out {{dir}}", ("--out", "empty_dir", "is a folder")),
    Case("build-out-unwritable", f"{_BUILD} panos {{panos}} --out {{unwritable}}/g.json",
         ("--out", "/proc", "cannot write")),
    Case("build-out-under-a-file", f"{_BUILD} panos {{panos}} --out {{file}}/g.json", ("--out", "notes.txt")),
    Case("build-out-missing", f"{_BUILD} panos {{panos}}", ("--out",)),
    Case("build-from-missing", "graph build --out {new}.json", ("--from",)),
    # ------------------------------------------------------------------ graph build: option values and kinds
    Case("build-positions-with-osm", f"{_BUILD} osm {{osm}} --out {{new}}.json --positions {{pos_ok}}",
         ("--positions", "--from images")),
    Case("build-bbox-with-panos", f"{_BUILD} panos {{panos}} --out {{new}}.json --bbox 1 2 3 4",
         ("--bbox", "--from osm")),
    Case("build-drop-dangling-with-images", f"{_BUILD} images {{images}} --out {{new}}.json --drop-dangling",
         ("--drop-dangling", "--from panos")),
    Case("build-bbox-inverted", f"{_BUILD} osm {{osm}} --out {{new}}.json --bbox 52.6 13 52.5 14", ("--bbox",)),
    Case("build-bbox-three-values", f"{_BUILD} osm {{osm}} --out {{new}}.json --bbox 1 2 3", ("--bbox",)),
    Case("build-min-component-zero", f"{_BUILD} panos {{panos}} --out {{new}}.json --min-component-size 0",
         ("--min-component-size", "'0'")),
    Case("build-min-component-text", f"{_BUILD} panos {{panos}} --out {{new}}.json --min-component-size many",
         ("--min-component-size", "'many'")),
    Case("build-spacing-negative", f"{_BUILD} osm {{osm}} --out {{new}}.json --spacing -5", ("--spacing", "-5")),
    Case("build-max-gap-nan", f"{_BUILD} images {{images}} --out {{new}}.json --max-gap-s nan", ("--max-gap-s",)),
    Case("build-junction-radius-zero", f"{_BUILD} images {{images}} --out {{new}}.json --junction-radius 0",
         ("--junction-radius",)),
    Case("build-declination-inf", f"{_BUILD} images {{images}} --out {{new}}.json --declination inf",
         ("--declination",)),
    Case("build-order-unknown", f"{_BUILD} images {{images}} --out {{new}}.json --order random",
         ("--order", "random")),
    Case("build-positions-missing", f"{_BUILD} images {{images}} --out {{new}}.json --positions {{root}}/nope.csv",
         ("--positions", "nope.csv")),
    Case("build-positions-no-lon", f"{_BUILD} images {{images}} --out {{new}}.json --positions {{pos_nolon}}",
         ("pos_nolon.csv", "lon")),
    Case("build-positions-match-nothing",
         f"{_BUILD} images {{images}} --out {{new}}.json --positions {{pos_elsewhere}}",
         ("pos_elsewhere.csv", "other/x.jpg")),
    # ------------------------------------------------------------------ graph stats
    Case("stats-missing", "graph stats {root}/nope.json", ("nope.json", "not found")),
    Case("stats-folder", "graph stats {dir}", ("empty_dir", "folder")),
    Case("stats-not-json", "graph stats {graph_broken}", ("broken.json", "not valid JSON")),
    Case("stats-version-string", "graph stats {graph_v1str}", ("v1str.json", "version must be the integer 1")),
    Case("stats-version-unknown", "graph stats {graph_v9}", ("v9.json", "version 9 is not supported")),
    Case("stats-wrong-schema", "graph stats {graph_schema}", ("schema.json", "something/else")),
    Case("stats-no-argument", "graph stats", ("graph",)),
    # ------------------------------------------------------------------ graph plot
    Case("plot-unknown-extension", "graph plot {graph} --out {new}.xyz", ("--out", "'.xyz'", ".png")),
    Case("plot-no-extension", "graph plot {graph} --out {new}", ("--out", "no extension", ".png")),
    Case("plot-out-is-folder", "graph plot {graph} --out {dir}", ("--out", "empty_dir")),
    Case("plot-out-unwritable", "graph plot {graph} --out {unwritable}/g.png", ("--out", "cannot write")),
    Case("plot-bbox-inverted", "graph plot {graph} --out {new}.png --bbox 10 0 0 10", ("--bbox",)),
    Case("plot-graph-missing", "graph plot {root}/nope.json --out {new}.png", ("nope.json",)),
    Case("plot-graph-not-a-graph", "graph plot {file} --out {new}.png", ("notes.txt", "not valid JSON")),
    # ------------------------------------------------------------------ synth
    Case("synth-negative-seed", "synth --seed -1 --out {new}", ("--seed", "'-1'")),
    Case("synth-seed-text", "synth --seed abc --out {new}", ("--seed", "'abc'")),
    Case("synth-out-is-file", "synth --out {file}", ("--out", "notes.txt", "is a file")),
    Case("synth-out-under-file", "synth --out {file}/city", ("--out", "notes.txt")),
    Case("synth-out-unwritable", "synth --out {unwritable}/city", ("--out", "cannot write")),
    Case("synth-out-foreign-folder", "synth --out {foreign}", ("foreign", "synth.json", "--out")),
    Case("synth-out-missing", "synth --preset tiny", ("--out",)),
    Case("synth-queries-negative", "synth --queries -3 --out {new}", ("--queries", "'-3'")),
    Case("synth-workers-zero", "synth --workers 0 --out {new}", ("--workers", "'0'")),
    Case("synth-preset-unknown", "synth --preset huge --out {new}", ("--preset", "huge")),
    Case("synth-fov-unlisted", "synth --fov 45 --out {new}", ("--fov", "45")),
    Case("synth-difficulty-unknown", "synth --difficulty insane --out {new}", ("--difficulty", "insane")),
    Case("synth-data-root-missing", "synth --preset manhattan --data-root {root}/nodata --out {new}",
         ("--data-root", "nodata")),
    Case("synth-data-root-without-touchdown", "synth --preset manhattan --data-root {dir} --out {new}",
         ("--data-root", "manhattan-touchdown")),
    # ------------------------------------------------------------------ train-crossview
    Case("train-crossview-data-missing", "train-crossview --data {root}/nocity --out {new}", ("--data", "nocity")),
    Case("train-crossview-data-not-a-city", "train-crossview --data {dir} --out {new}",
         ("--data", "empty_dir", "manifest.json")),
    Case("train-crossview-data-unknown-kind", "train-crossview --data {graph} --out {new}",
         ("--data", "graph.json", "'.json'")),
    Case("train-crossview-out-is-file", "train-crossview --data {dir} --out {file}", ("--out", "notes.txt")),
    Case("train-crossview-eval-without-weights", "train-crossview --data {dir} --out {new} --eval-only",
         ("--weights", "--eval-only")),
    Case("train-crossview-weights-missing",
         "train-crossview --data {dir} --out {new} --eval-only --weights {root}/none.safetensors",
         ("--weights", "none.safetensors")),
    Case("train-crossview-weights-without-eval", "train-crossview --data {dir} --out {new} --weights {file}",
         ("--weights", "--init")),
    Case("train-crossview-fovs-bad", "train-crossview --data {dir} --out {new} --fovs 90,wide", ("--fovs", "90,wide")),
    Case("train-crossview-fovs-range", "train-crossview --data {dir} --out {new} --fovs 90,200", ("--fovs", "90,200")),
    Case("train-crossview-image-size-small", "train-crossview --data {dir} --out {new} --image-size 16",
         ("--image-size", "'16'")),
    Case("train-crossview-arch-unknown", "train-crossview --data {dir} --out {new} --arch resnet50",
         ("--arch", "resnet50")),
    Case("train-crossview-out-holds-a-run", "train-crossview --data {dir} --out {case}",
         ("--out", "train_state.pt", "--resume"), setup=lambda f: (f / "train_state.pt").write_bytes(b"state")),
    Case("train-crossview-init-missing", "train-crossview --data {dir} --out {new} --init {root}/nobackbone.pth",
         ("--init", "nobackbone.pth")),
    # ------------------------------------------------------------------ the top level
    Case("no-command", "", ("COMMAND",)),
    Case("unknown-command", "localize x", ("'localize'",)),
    Case("graph-no-action", "graph", ("ACTION",)),
    Case("unknown-option", "graph stats {graph} --colour", ("--colour",)),
    # ------------------------------------------------------------------ the pipeline: precompute, localise, evaluate, demo
    Case("precompute-missing-city", "precompute {root}/nope", ("CITY", "nope")),
    Case("precompute-not-a-city", "precompute {dir}", ("empty_dir", "graph.json")),
    Case("precompute-zero-workers", "precompute {root} --workers 0", ("--workers",)),
    Case("precompute-unknown-matcher", "precompute {root} --matcher nope", ("'nope'",)),
    Case("precompute-store-is-file", "precompute {root} --store {file}", ("--store", "notes.txt")),
    Case("precompute-tiny-crops", "precompute {root} --size 10 10", ("--size",)),
    Case("localise-no-store", "localise {root} {file} --out {new}.geojson", ("refstore", "peng-geo precompute")),
    Case("localise-bad-extension", "localise {root} {file} --out {new}.txt", ("--out",)),
    Case("localise-heading-count", "localise {root} {file} {file} --heading 1 2 3 --out {new}.geojson",
         ("--heading",)),
    Case("localise-nan-heading", "localise {root} {file} --heading nan --out {new}.geojson", ("--heading",)),
    Case("localise-gnss-out-of-range", "localise {root} {file} --gnss 95 0 10 --out {new}.geojson", ("--gnss",)),
    Case("localise-plots-is-file", "localise {root} {file} --plots {file} --out {new}.geojson", ("--plots",)),
    Case("evaluate-no-out", "evaluate {root}", ("--out",)),
    Case("evaluate-not-synthetic", "evaluate {root} --out {new}", ("manifest.json",)),
    Case("evaluate-zero-queries", "evaluate {root} --out {new} --queries 0", ("--queries",)),
    Case("demo-unknown-difficulty", "demo --difficulty extreme --out {new}", ("--difficulty",)),
    Case("demo-out-is-file", "demo --out {file}", ("--out", "notes.txt")),
    Case("demo-zero-queries", "demo --queries 0 --out {new}", ("--queries",)),
    Case("demo-negative-gnss-sigma", "demo --gnss-sigma -3 --out {new}", ("--gnss-sigma",)),
    # ------------------------------------------------------------------ refine
    Case("refine-city-missing", "refine {root}/nocity", ("CITY", "nocity")),
    Case("refine-city-not-a-city", "refine {dir}", ("CITY", "empty_dir", "graph.json")),
    Case("refine-no-store", "refine {root} --out {new}", ("refstore", "precompute", "--no-relative")),
    Case("refine-store-missing", "refine {root} --store {root}/nostore --out {new}", ("--store", "nostore")),
    Case("refine-out-is-file", "refine {root} --out {file}", ("--out", "notes.txt")),
    Case("refine-out-is-city", "refine {root} --out {root}", ("--out", "city folder itself")),
    Case("refine-workers-zero", "refine {root} --workers 0", ("--workers", "'0'")),
    Case("refine-camera-height-negative", "refine {root} --camera-height -2", ("--camera-height", "'-2'")),
]


def _snapshot(*roots: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``roots`` with its size and modification time, and every folder (existence only: the
    commands' writability probe creates and removes a temp file, which touches a folder's mtime)."""
    out = {}
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            out.update({os.path.join(dirpath, d): (0, 0) for d in dirnames})
            for name in filenames:
                st = os.stat(os.path.join(dirpath, name))
                out[os.path.join(dirpath, name)] = (st.st_size, st.st_mtime_ns)
    return out


def run_peng_geo(argv: list[str]) -> int:
    """``peng-geo`` in this process, exactly as the console script runs it (``sys.exit(main())``)."""
    try:
        return main(argv)
    except SystemExit as exc:   # argparse's usage errors and --help
        return exc.code if isinstance(exc.code, int) else 1


def test_catalogue_is_large_and_ids_unique():
    assert len(CASES) >= 40 and len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, world, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("PENG_GEO_DEBUG", raising=False)
    tracebacks = tmp_path / "tracebacks"
    tracebacks.mkdir()
    monkeypatch.setenv("PENG_GEO_TRACEBACK_DIR", str(tracebacks))
    case_dir = tmp_path / "case"
    case_dir.mkdir()
    if case.setup is not None:
        case.setup(case_dir)
    argv = shlex.split(case.argv.format(**{k: str(v) for k, v in world.items()}, case=case_dir))
    before = _snapshot(world["root"], case_dir)
    code = run_peng_geo(argv)
    out, err = capsys.readouterr()
    assert code == case.code, f"exit code {code}, stderr:\n{err}"
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert lines[0].startswith("peng-geo") and ": error: " in lines[0] and "Traceback" not in err
    for needle in case.mentions:
        assert needle in lines[0], f"{needle!r} not named in: {lines[0]}"
    assert _snapshot(world["root"], case_dir) == before, "files were created, changed or removed"
    assert not list(tracebacks.iterdir()), "an internal error was reported"
