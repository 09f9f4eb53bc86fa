"""Session-scoped synthetic-city fixtures (registered in conftest.py only), and ``city_part``: a few edges of a
city as a city of their own."""
from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_dir(tmp_path_factory):
    """The tiny city (realistic difficulty, seed 0), generated once with two worker processes."""
    from peng_geo.synth import generate_city
    out = tmp_path_factory.mktemp("synth") / "tiny"
    summary = generate_city(out, preset="tiny", seed=0, difficulty_name="realistic", workers=2, progress=False)
    assert summary["skipped"] == 0
    return out


@pytest.fixture(scope="session")
def tiny_plan():
    from peng_geo.synth.dataset import make_plan
    return make_plan("tiny", 0, "realistic")


@pytest.fixture(scope="session")
def tiny_model(tiny_plan):
    """The renderable tiny city, built in this process."""
    from peng_geo.synth.dataset import build_city_for
    return build_city_for(tiny_plan)


@pytest.fixture(scope="session")
def photo_dir(tmp_path_factory):
    """The tiny city (realistic, seed 0) with reference photos (varied heading, pitch, roll, FOV, principal point)
    instead of panoramas, generated once with two worker processes."""
    from peng_geo.synth import generate_city
    out = tmp_path_factory.mktemp("synth-photos") / "tiny-photos"
    summary = generate_city(out, preset="tiny", seed=0, difficulty_name="realistic", workers=2, progress=False,
                            reference_photos=True)
    assert summary["skipped"] == 0
    return out


#: The tiny city with one query and one 60 m drive (the graph, and so a store of :func:`tiny_dir`, is the same).
DRIVE_ARGS = dict(preset="tiny", seed=0, difficulty_name="realistic", n_queries=1, n_drives=1, drive_length_m=60.0)


@pytest.fixture(scope="session")
def drive_dir(tmp_path_factory):
    """The tiny city with one query and one 60 m drive (``DRIVE_ARGS``), rendered with one worker (tests compare
    it with a two-worker render)."""
    from peng_geo.synth import generate_city
    out = tmp_path_factory.mktemp("synth-drive") / "tiny-drive"
    summary = generate_city(out, workers=1, progress=False, **DRIVE_ARGS)
    assert summary["skipped"] == 0
    return out


def city_part(src: Path, out: Path, edges: Sequence[int]) -> Path:
    """A city of its own in ``out`` made of the edges ``edges`` of the (synthetic) city ``src``: graph.json with
    those edges' nodes and every node column (images, tiles, cameras, yaws), the image folders linked in, and when
    ``src`` has a manifest, the truth of those nodes and of the queries on those edges (edge ``edges[k]`` is the
    part's edge k). For tests whose fact is per node, per query or per scheduler, not per city: precomputing or
    refining a few edges shows it at a fraction of the whole city's cost."""
    from peng_geo.graph.io import load_graph, save_graph
    from peng_geo.graph.model import CityGraph
    from peng_geo.synth.dataset import manifest_image_paths
    g = load_graph(src / "graph.json")
    chains = [[g.edges[k].u, *g.edges[k].secondary, g.edges[k].v] for k in edges]
    used = sorted({i for c in chains for i in c})
    new = {old: k for k, old in enumerate(used)}
    man = json.loads((src / "manifest.json").read_text(encoding="utf-8")) if (src / "manifest.json").is_file() else None
    refs = [*g.street_images, *g.satellite_images, *(manifest_image_paths(man) if man else [])]
    out.mkdir(parents=True)
    for top in {ref.split("/")[0] for ref in refs if ref is not None}:
        (out / top).symlink_to((src / top).resolve(), target_is_directory=True)
    part = CityGraph.from_chains(node_ids=[g.node_ids[i] for i in used], lat=g.lat[used], lon=g.lon[used],
                                 chains=[[new[i] for i in c] for c in chains], yaw_deg=g.yaw_deg[used], frame=g.frame,
                                 street_images=[g.street_images[i] for i in used],
                                 satellite_images=[g.satellite_images[i] for i in used],
                                 cameras=[g.cameras[i] for i in used], metadata=dict(g.metadata))
    save_graph(part, out / "graph.json")
    if man is not None:
        man["nodes"] = [{**man["nodes"][i], "index": new[i]} for i in used]
        man["queries"] = [{**q, "edge": list(edges).index(q["edge"])} for q in man["queries"] if q["edge"] in edges]
        man.pop("orthophoto", None)           # the part's nodes have their own tiles
        (out / "manifest.json").write_text(json.dumps(man), encoding="utf-8")
    return out
