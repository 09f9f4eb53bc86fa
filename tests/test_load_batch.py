"""Load test (issue 22): a batch on the tiny city with a poisoned query of every kind, among them a real
20000x20000 PNG (1.2 MB on disk, 1.2 GB decoded), run in a child process so that its peak memory is measurable.
The batch must complete, every poisoned query fail naming its problem before any matching, the good queries give
the answers of single runs, and the peak RSS stay under 1 GB. Also: a 1x1 panorama is refused as a view."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.load_batch import POISON_KINDS, batch_plan, make_poison, run_batch_subprocess
from peng_geo.errors import ImageError
from peng_geo.localisation import Query
from peng_geo.localise.config import PipelineConfig
from peng_geo.pipeline import MIN_QUERY_SIDE, PEnG
from peng_geo.synth import load_synth_city

PEAK_RSS_LIMIT_MB = 1024.0


def test_a_poisoned_batch_completes_with_bounded_memory(tiny_store, tmp_path: Path) -> None:
    city_dir, store, _ = tiny_store
    good = load_synth_city(city_dir).queries
    poison = make_poison(tmp_path / "poison", good[0].image)
    assert poison["bomb"].stat().st_size < 2_000_000                # a bomb: small on disk, 1.2 GB decoded
    # 4 good queries, every kind of poison once (the bomb first), then the first 2 good ones again
    plan = batch_plan(4, len(good), poison_every=0) + [["poison", k] for k in POISON_KINDS] + [["good", 0],
                                                                                               ["good", 1]]
    s = run_batch_subprocess(city_dir, store, plan, poison, tmp_path / "run", timeout_s=300)

    assert s["n"] == len(plan)                                      # the batch completed
    assert s["batch_peak_rss_mb"] < PEAK_RSS_LIMIT_MB, s["batch_peak_rss_mb"]   # the bomb was never decoded
    assert s["peak_rss_mb"] < PEAK_RSS_LIMIT_MB, s["peak_rss_mb"]
    for (what, kind), r in zip(s["kinds"], s["results"]):
        if what == "poison":
            assert not r["success"], r
            # named before any matching: the reason is the image's, not a stage's
            assert r["reason"].startswith("query image: ") and POISON_KINDS[kind] in r["reason"], r
            assert Path(poison[kind]).name in r["reason"], r
    bomb = next(r for k, r in zip(s["kinds"], s["results"]) if k == ["poison", "bomb"])
    assert "limit 64 MP" in bomb["reason"]
    good_results = [r for k, r in zip(s["kinds"], s["results"]) if k[0] == "good"]
    assert sum(r["success"] for r in good_results) >= len(good_results) - 1, good_results
    assert s["good_identical_to_single"] == len(good_results)       # the poison changed no good answer


def test_tiny_and_truncated_queries_fail_before_matching(tiny_store, tmp_path: Path) -> None:
    """In-process, with arrays too: a query under MIN_QUERY_SIDE px or a damaged file fails with that reason and no
    stage-1 candidates (nothing was matched); the camera is not even looked at."""
    city_dir, store, _ = tiny_store
    q = load_synth_city(city_dir).queries[0]
    poison = make_poison(tmp_path, q.image)
    peng = PEnG(city_dir, PipelineConfig(retrieval="sameview"), store_dir=store)
    cases = {"one-pixel": (poison["one-pixel"], "too small: 1x1 px, at least 32 px per side"),
             "array": (np.zeros((20, 600, 3), np.uint8), f"image array is too small: 600x20 px, at least "
                                                         f"{MIN_QUERY_SIDE} px"),
             "truncated-png": (poison["truncated-png"], "corrupt (truncated)"),
             "truncated-jpeg": (poison["truncated-jpeg"], "corrupt (truncated)")}
    for name, (image, words) in cases.items():
        fix = peng.localise_query(Query(image, camera=q.camera, heading_deg=float(q.yaw_deg), id=name))
        assert not fix.success and fix.reason.startswith("query image: ") and words in fix.reason, (name, fix.reason)
        assert not fix.candidates and not fix.estimates and "stage" not in fix.reason


def test_a_one_pixel_panorama_is_refused_as_a_view(tiny_store, tmp_path: Path, monkeypatch) -> None:
    """precompute's node task loads the panorama through the one decoder: a 1x1 one fails that node with the
    reason (the precompute report lists it), before any crop or feature is written."""
    import cv2

    from peng_geo.references.precompute import compute_node
    from peng_geo.references.store import ReferenceStore

    city_dir, _, _ = tiny_store
    one = tmp_path / "pano-1x1.jpg"
    cv2.imwrite(str(one), np.zeros((1, 1, 3), np.uint8))
    store = ReferenceStore.create(city_dir, tmp_path / "store")      # a store of its own: the shared one stays
    monkeypatch.setattr(store, "street_image_path", lambda node: one)
    with pytest.raises(ImageError, match=r"pano-1x1\.jpg is too small: 1x1 px"):
        compute_node(store, store.config.make_matcher(), 0)
    assert not store.node_file(0).exists() and not any((tmp_path / "store").rglob("*.jpg"))
