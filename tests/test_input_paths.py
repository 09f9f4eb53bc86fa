"""Paths read from input files stay inside their own folder (issue 22): graph.json's image columns, synthetic-city
manifests, ``graph build --positions`` files and cross-view training CSVs.

The helper (:func:`peng_geo.fileio.resolve_inside`) is tested on its own, then every reader end to end: an outside
path (``../``-escapes, absolute paths elsewhere) is refused with one clear error naming the file, the node or row,
the path and the opt-in, and **the outside file is never opened** (an audit hook records every ``open`` while the
refused call runs); with the opt-in (``--allow-outside-paths``, ``PENG_GEO_ALLOW_OUTSIDE_PATHS=1``,
``allow_outside_paths()``) the same inputs work. The CLI rows follow tests/test_bad_inputs.py's catalogue: one line
on stderr, exit 2, nothing created or changed.
"""
from __future__ import annotations

import json
import os
import shlex
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest

from peng_geo.fileio import (ALLOW_OUTSIDE_PATHS_ENV, OutsidePathError, allow_outside_paths, link_source_images,
                             outside_paths_allowed, resolve_inside)
from peng_geo.graph.io import load_graph, save_graph
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import save_image
from test_bad_inputs import Case, _snapshot, run_peng_geo
from test_graph_builders import ORIGIN, T0, direct, write_geotagged

# ---------------------------------------------------------------------------------------------- what gets opened
_OPENED: list[str] | None = None


def _audit(event: str, args: tuple) -> None:
    if _OPENED is not None and event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
        _OPENED.append(os.path.abspath(os.fsdecode(args[0])))


sys.addaudithook(_audit)     # process-wide and permanent, so it records only inside opened_files()


@contextmanager
def opened_files() -> Iterator[list[str]]:
    """Every path opened (builtins.open, os.open, ...) in this process while the block runs."""
    global _OPENED
    _OPENED = []
    try:
        yield _OPENED
    finally:
        _OPENED = None


@pytest.fixture(autouse=True)
def _no_opt_in(monkeypatch):
    """Every test starts with outside paths refused, whatever the shell that runs the suite sets."""
    monkeypatch.delenv(ALLOW_OUTSIDE_PATHS_ENV, raising=False)


# ---------------------------------------------------------------------------------------------- the helper
def test_paths_inside_the_folder_resolve_to_their_normalised_form(tmp_path):
    base = tmp_path / "city"
    assert resolve_inside(base, "panos/a.jpg", what="w") == base / "panos" / "a.jpg"
    assert resolve_inside(base, "./panos/x/../a.jpg", what="w") == base / "panos" / "a.jpg"
    assert resolve_inside(base, str(base / "sat" / "b.png"), what="w") == base / "sat" / "b.png"   # absolute inside
    assert resolve_inside("rel/city", "a/../b.jpg", what="w") == Path("rel/city/b.jpg")          # relative base


@pytest.mark.parametrize("ref, why", [("../x.jpg", "climbs out"), ("panos/../../x.jpg", "climbs out"),
                                      ("../../../../../../etc/passwd", "climbs out"),
                                      ("/etc/passwd", "absolute path outside"), ("", "names the folder"),
                                      ("panos/..", "names the folder"),
                                      ("../city2/a.jpg", "climbs out")])      # a sibling sharing the folder's prefix
def test_paths_outside_the_folder_are_refused_naming_file_path_and_opt_in(tmp_path, ref, why):
    base = tmp_path / "city"
    with pytest.raises(OutsidePathError) as info:
        resolve_inside(base, ref, what="city/graph.json: node 'n7' street_image")
    api, cli = str(info.value), info.value.cli_message()
    for text in (api, cli):
        assert text.startswith("city/graph.json: node 'n7' street_image: ") and repr(ref) in text
        assert why in text and str(base) in text
    assert ALLOW_OUTSIDE_PATHS_ENV in api and "--allow-outside-paths" in cli
    assert not isinstance(info.value, ValueError)      # ours, not a bug's ValueError


def test_the_opt_in_by_argument_environment_and_context(tmp_path, monkeypatch):
    base = tmp_path / "city"
    assert resolve_inside(base, "../x.jpg", what="w", allow_outside=True) == tmp_path / "x.jpg"
    assert not outside_paths_allowed()
    with allow_outside_paths():
        assert outside_paths_allowed() and resolve_inside(base, "/etc/passwd", what="w") == Path("/etc/passwd")
    assert not outside_paths_allowed() and ALLOW_OUTSIDE_PATHS_ENV not in os.environ    # restored, no leak
    with allow_outside_paths(False):                  # False changes nothing: it does not override the environment
        assert not outside_paths_allowed()
    for value, allowed in (("1", True), ("yes", True), ("0", False), ("false", False), ("", False)):
        monkeypatch.setenv(ALLOW_OUTSIDE_PATHS_ENV, value)
        assert outside_paths_allowed() is allowed
        with allow_outside_paths(False):
            assert outside_paths_allowed() is allowed
    with pytest.raises(OutsidePathError):             # an explicit False wins over the setting
        resolve_inside(base, "../x.jpg", what="w", allow_outside=False)


def test_symlink_policy_is_lexical_links_inside_are_followed(tmp_path):
    """A symlink placed in the folder is followed wherever it points (images on another disk, refine's source/
    links); a '..' after it is folded lexically, so what is opened is what was checked, never the link's parent."""
    elsewhere, base = tmp_path / "disk2" / "panos", tmp_path / "city"
    elsewhere.mkdir(parents=True)
    base.mkdir()
    (elsewhere / "a.jpg").write_bytes(b"pano")
    (tmp_path / "disk2" / "secret.txt").write_text("not for the city")
    (base / "panos").symlink_to(elsewhere, target_is_directory=True)
    linked = resolve_inside(base, "panos/a.jpg", what="w")
    assert linked == base / "panos" / "a.jpg" and linked.read_bytes() == b"pano"
    # the OS would open panos/../secret.txt as disk2/secret.txt; the helper returns city/secret.txt, which is absent
    folded = resolve_inside(base, "panos/../secret.txt", what="w")
    assert folded == base / "secret.txt" and not folded.exists()
    with pytest.raises(OutsidePathError):
        resolve_inside(base, "panos/../../disk2/secret.txt", what="w")


def test_link_source_images_keeps_a_derived_city_inside_its_folder(tmp_path):
    src, out = tmp_path / "city", tmp_path / "city" / "refined"     # refine's default: OUT inside the source
    save_image(src / "panos" / "a.jpg", np.zeros((8, 16, 3), np.uint8))
    (src / "top.jpg").write_bytes(b"x")
    linked = link_source_images(out, src, ["panos/a.jpg", "./top.jpg", None, "panos/a.jpg"], what="w")
    assert linked == {"panos/a.jpg": "source/panos/a.jpg", "./top.jpg": "source/top.jpg"}
    for ref in linked.values():
        assert (out / resolve_inside(out, ref, what="w").relative_to(out)).is_file()
    assert (out / "source" / "panos").is_symlink() and os.readlink(out / "source" / "panos") == str(src / "panos")
    assert not (out / "source" / "refined").exists()       # per entry: no link back to the source's root, no loop
    again = link_source_images(out, src, ["panos/a.jpg"], what="w")                  # a rerun keeps the links
    assert again == {"panos/a.jpg": "source/panos/a.jpg"}
    with pytest.raises(OutsidePathError):
        link_source_images(out, src, ["../elsewhere.jpg"], what="w")
    with allow_outside_paths():                  # an allowed outside path stays outside, by its absolute name
        assert link_source_images(out, src, ["../e.jpg"], what="w") == {"../e.jpg": str(tmp_path / "e.jpg")}


# ---------------------------------------------------------------------------------------------- graph.json
def _pano(path: Path, seed: int = 0) -> Path:
    """A small textured panorama (blocky noise: features that match)."""
    rng = np.random.default_rng(seed)
    img = (rng.random((32, 64, 3)) * 255).astype(np.uint8)
    save_image(path, np.kron(img, np.ones((4, 4, 1), np.uint8)))
    return path


def _city(folder: Path, street: list[str | None], satellite: list[str | None] | None = None) -> Path:
    """A two-node city (one 10 m edge, nodes 'a' and 'b') whose graph.json names ``street`` / ``satellite``."""
    folder.mkdir(parents=True, exist_ok=True)
    g = CityGraph.from_chains(node_ids=["a", "b"], lat=np.array([ORIGIN[0], direct(ORIGIN, 0, 10)[0]]),
                              lon=np.array([ORIGIN[1], ORIGIN[1]]), chains=[[0, 1]], yaw_deg=np.zeros(2),
                              street_images=street, satellite_images=satellite)
    save_graph(g, folder / "graph.json")
    return folder


def test_graph_json_outside_paths_are_refused_before_any_image_is_opened(tmp_path):
    from peng_geo.references.store import ReferenceStore
    outside = _pano(tmp_path / "elsewhere" / "pano.jpg")
    city = _city(tmp_path / "city", ["panos/a.jpg", str(outside)])
    _pano(city / "panos" / "a.jpg")
    with opened_files() as opened, pytest.raises(OutsidePathError) as info:
        ReferenceStore.create(city)
    assert f"{city / 'graph.json'}: node 'b' (index 1) street_image" in str(info.value)
    assert str(outside) in str(info.value)
    assert str(outside) not in opened and not (city / "refstore").exists()
    # '..' escapes and the satellite column the same; graph stats / plot read no image and still open the file
    for column, ref in (("street_image", "../../../../etc/passwd"), ("satellite_image", "../elsewhere/pano.jpg")):
        bad = _city(tmp_path / f"bad-{column}", ["panos/a.jpg", ref if column == "street_image" else None],
                    [None, ref] if column == "satellite_image" else None)
        with opened_files() as opened, pytest.raises(OutsidePathError, match=rf"node 'b' \(index 1\) {column}"):
            load_graph(bad / "graph.json")
        assert not any(p.endswith(("passwd", "pano.jpg")) for p in opened)
        assert load_graph(bad / "graph.json", check_paths=False).num_nodes == 2


def test_graph_json_paths_are_kept_in_their_checked_normalised_form(tmp_path):
    city = _city(tmp_path / "city", ["./panos/x/../a.jpg", None], [None, "sat//b.png"])
    g = load_graph(city / "graph.json")
    assert g.street_images == ["panos/a.jpg", None] and g.satellite_images == [None, "sat/b.png"]


def test_an_allowed_outside_image_is_read_and_cropped(tmp_path):
    """With the opt-in the absolute path elsewhere works: precompute reads it and writes its crops."""
    from peng_geo.references.precompute import precompute
    from peng_geo.references.store import StoreConfig
    from peng_geo.references.views import ViewOptions
    outside = _pano(tmp_path / "elsewhere" / "pano.jpg")
    city = _city(tmp_path / "city", ["panos/a.jpg", str(outside)])
    _pano(city / "panos" / "a.jpg")
    config = StoreConfig(views=ViewOptions(size=(64, 64)))
    with allow_outside_paths(), opened_files() as opened:
        precompute(city, config=config, workers=1, progress=False)
    assert str(outside) in opened
    assert sorted(p.name.split("@")[0] for p in (city / "refstore" / "crops").iterdir()) == ["a", "a", "b", "b"]


# ---------------------------------------------------------------------------------------------- manifests
def test_a_synthetic_manifest_naming_outside_files_is_refused(tmp_path):
    from peng_geo.synth import load_synth_city
    from peng_geo.synth.dataset import FORMAT
    city = _city(tmp_path / "city", [None, None])
    man = {"format": FORMAT, "queries": [], "nodes": [{"index": 0, "id": "a", "panorama": "../../etc/passwd"}]}
    (city / "manifest.json").write_text(json.dumps(man))
    with opened_files() as opened, pytest.raises(OutsidePathError) as info:
        load_synth_city(city)
    assert f"{city / 'manifest.json'}: nodes[0] ('a') panorama" in str(info.value)
    assert "'../../etc/passwd'" in str(info.value) and not any(p.endswith("passwd") for p in opened)


# ---------------------------------------------------------------------------------------------- positions files
def _images(folder: Path, n: int = 3) -> Path:
    for k in range(n):
        write_geotagged(folder / f"img{k}.jpg", direct(ORIGIN, 0, 10.0 * k), T0 + timedelta(seconds=k), heading=0.0)
    return folder


def test_a_positions_file_naming_outside_files_is_refused(tmp_path):
    from peng_geo.graph.images import build_from_images
    images = _images(tmp_path / "imgs")
    write_geotagged(tmp_path / "outside.jpg", ORIGIN, T0, heading=0.0)
    pos = tmp_path / "pos.csv"
    pos.write_text(f"file,lat,lon\nimg0.jpg,{ORIGIN[0]},{ORIGIN[1]}\n../outside.jpg,{ORIGIN[0]},{ORIGIN[1]}\n")
    with opened_files() as opened, pytest.raises(OutsidePathError) as info:
        build_from_images(images, positions=pos)
    assert str(info.value).startswith(f"{pos}: line 3: file: the path '../outside.jpg' climbs out of the folder")
    assert str(tmp_path / "outside.jpg") not in opened
    with allow_outside_paths():          # allowed, the row names no image of the folder: counted as unmatched
        g = build_from_images(images, positions=pos)
    assert g.metadata["build"]["positions_matched"] == 1 and g.metadata["build"]["positions_unmatched"] == 1
    # names inside the folder are normalised: './a/../img1.jpg' and the absolute path of img2 match their images
    pos.write_text(f"file,lat,lon\n./x/../img1.jpg,{ORIGIN[0]},{ORIGIN[1]}\n{images / 'img2.jpg'},52.6,13.4\n")
    g = build_from_images(images, positions=pos)
    assert g.metadata["build"]["positions_matched"] == 2
    assert g.lat[g.index_of("img2.jpg")] == pytest.approx(52.6)


# ---------------------------------------------------------------------------------------------- training CSVs
def test_a_training_csv_naming_files_outside_its_folder_is_refused(tmp_path):
    from peng_geo.crossview.data import CsvPairs
    tile, street = _pano(tmp_path / "outside" / "sat.png"), _pano(tmp_path / "outside" / "street.jpg", 1)
    csv_path = tmp_path / "splits" / "train.csv"
    csv_path.parent.mkdir()
    for row in ("../outside/sat.png,../outside/street.jpg", f"{tile},{street}"):
        csv_path.write_text(row + "\n")
        with opened_files() as opened, pytest.raises(OutsidePathError) as info:
            CsvPairs(csv_path)
        assert str(info.value).startswith(f"{csv_path}, line 1: aerial path: the path ")
        assert not any(p.startswith(str(tmp_path / "outside")) for p in opened)
        with allow_outside_paths():
            pairs = CsvPairs(csv_path)
        assert len(pairs) == 1 and pairs.tile(0).shape == (128, 256, 3)
    csv_path.write_text("/etc/passwd,/etc/hostname\n")           # the case: two system files as a pair
    with pytest.raises(OutsidePathError, match="'/etc/passwd' is an absolute path outside"):
        CsvPairs(csv_path)


def test_a_vigor_split_naming_files_outside_its_image_folders_is_refused(tmp_path):
    from peng_geo.crossview.data import VigorPairs
    split = tmp_path / "splits" / "Town" / "train.txt"
    split.parent.mkdir(parents=True)
    _pano(tmp_path / "Town" / "panorama" / "p.jpg")
    _pano(tmp_path / "Town" / "satellite" / "satellite_52.5_13.4.png")
    split.write_text("p.jpg satellite_52.5_13.4.png 0 0\n../../../etc/passwd satellite_52.5_13.4.png 0 0\n")
    with pytest.raises(OutsidePathError, match=r"train\.txt, line 2: panorama: the path '../../../etc/passwd'"):
        VigorPairs(split)
    split.write_text("p.jpg satellite_52.5_13.4.png 0 0\n")
    assert len(VigorPairs(split)) == 1


# ---------------------------------------------------------------------------------------------- the CLI
@pytest.fixture(scope="module")
def outside_world(tmp_path_factory) -> dict[str, Path]:
    """Inputs naming files outside their folders, and a city precomputed with the opt-in (for localise)."""
    from peng_geo.references.precompute import precompute
    from peng_geo.references.store import StoreConfig
    from peng_geo.references.views import ViewOptions
    from peng_geo.synth.dataset import FORMAT
    root = tmp_path_factory.mktemp("outside")
    outside = _pano(root / "elsewhere" / "pano.jpg")
    w = {"root": root, "outside": outside, "new": root / "fresh" / "out"}
    w["passwd_city"] = _city(root / "passwd_city", [None, "../../../../../../etc/passwd"])
    w["abs_city"] = _city(root / "abs_city", ["panos/a.jpg", str(outside)])
    _pano(w["abs_city"] / "panos" / "a.jpg")
    with allow_outside_paths():
        precompute(w["abs_city"], config=StoreConfig(views=ViewOptions(size=(64, 64))), workers=1,
                   progress=False)
    w["query"] = _pano(root / "query.jpg", 2)
    w["synth_city"] = _city(root / "synth_city", [None, None])
    (w["synth_city"] / "manifest.json").write_text(json.dumps(
        {"format": FORMAT, "queries": [], "nodes": [{"index": 0, "id": "a", "panorama": str(outside)}]}))
    w["images"] = _images(root / "images")
    w["pos_outside"] = root / "pos_outside.csv"
    w["pos_outside"].write_text(f"file,lat,lon\nimg0.jpg,{ORIGIN[0]},{ORIGIN[1]}\n/etc/passwd,52.5,13.4\n")
    w["train_csv"] = root / "splits" / "train.csv"
    w["train_csv"].parent.mkdir()
    w["train_csv"].write_text(f"{outside},../elsewhere/pano.jpg\n")
    return w


_OPT_IN = ("--allow-outside-paths",)
CASES: list[Case] = [
    Case("precompute-graph-dotdot", "precompute {passwd_city} --workers 1",
         ("passwd_city/graph.json", "node 'b'", "street_image", "'../../../../../../etc/passwd'", *_OPT_IN)),
    Case("precompute-graph-absolute", "precompute {root}/abs_city --workers 1 --store {new}",
         ("abs_city/graph.json", "node 'b'", "elsewhere/pano.jpg", "absolute path", *_OPT_IN)),
    Case("localise-graph-absolute", "localise {abs_city} {query} --out {new}.geojson",
         ("abs_city/graph.json", "node 'b'", "elsewhere/pano.jpg", *_OPT_IN)),
    Case("refine-graph-dotdot", "refine {passwd_city} --out {new} --no-relative",
         ("passwd_city/graph.json", "node 'b'", "etc/passwd", *_OPT_IN)),
    Case("evaluate-manifest-absolute", "evaluate {synth_city} --out {new}",
         ("synth_city/manifest.json", "nodes[0] ('a') panorama", "elsewhere/pano.jpg", *_OPT_IN)),
    Case("train-crossview-csv-outside", "train-crossview --data {train_csv} --out {new} --epochs 1",
         ("splits/train.csv, line 1", "aerial path", "elsewhere/pano.jpg", *_OPT_IN)),
    Case("build-positions-outside", "graph build --from images {images} --out {new}.json --positions {pos_outside}",
         ("pos_outside.csv: line 3", "'/etc/passwd'", *_OPT_IN)),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_outside_path_on_the_command_line(case: Case, outside_world, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("PENG_GEO_DEBUG", raising=False)
    monkeypatch.setenv("PENG_GEO_TRACEBACK_DIR", str(tmp_path / "tracebacks"))
    argv = shlex.split(case.argv.format(**{k: str(v) for k, v in outside_world.items()}))
    before = _snapshot(outside_world["root"])
    with opened_files() as opened:
        code = run_peng_geo(argv)
    out, err = capsys.readouterr()
    assert code == case.code, f"exit code {code}, stderr:\n{err}"
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("peng-geo: error: ") and "Traceback" not in err, err
    for needle in case.mentions:
        assert needle in lines[0], f"{needle!r} not named in: {lines[0]}"
    assert _snapshot(outside_world["root"]) == before, "files were created, changed or removed"
    assert str(outside_world["outside"]) not in opened and not any(p.endswith("passwd") for p in opened)
    assert not (tmp_path / "tracebacks").exists()
    assert ALLOW_OUTSIDE_PATHS_ENV not in os.environ


def test_the_flag_opts_in_for_the_command_only(outside_world, tmp_path, capsys):
    """``--allow-outside-paths`` lets the same inputs through (here: graph build with the outside row counted as
    unmatched, localise reading the store of the city naming an image elsewhere), and the setting ends with it."""
    out = tmp_path / "g.json"
    assert run_peng_geo(["graph", "build", "--from", "images", str(outside_world["images"]), "--out", str(out),
                         "--positions", str(outside_world["pos_outside"]), "--allow-outside-paths"]) == 0
    assert json.loads(out.read_text())["metadata"]["build"]["positions_unmatched"] == 1
    assert ALLOW_OUTSIDE_PATHS_ENV not in os.environ
    code = run_peng_geo(["localise", str(outside_world["abs_city"]), str(outside_world["query"]), "--out",
                         str(tmp_path / "fix.geojson"), "--allow-outside-paths", "--backend", "oracle"])
    err = capsys.readouterr().err
    assert "outside" not in err and (tmp_path / "fix.geojson").is_file(), err   # it ran (the noise query may fail)
    assert code in (0, 1) and ALLOW_OUTSIDE_PATHS_ENV not in os.environ
