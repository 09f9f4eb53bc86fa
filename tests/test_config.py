"""The pipeline's configuration: one default per knob, and the stage-2 cache key derived from the fields."""
from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from peng_geo.localise.config import STAGE1_ONLY, PipelineConfig

ROOT = Path(__file__).resolve().parents[1]


def _changed(value):
    """A different valid value of the same kind as ``value``."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value * 1.5 if value < 0.6 else value * 0.5
    if isinstance(value, dict):
        return {"changed": 1}
    return None


def _alternative(config: PipelineConfig, f: dataclasses.Field):
    choices = {"mode": "hloc", "retrieval": "gnss", "stage2": "coarse", "refine": "relative",
               "joint_refinement": "never", "absolute_method": "opencv", "relative_method": "opencv-ransac",
               "query_max_side_px": 1024, "follow_window_px": 15}
    return choices.get(f.name, _changed(getattr(config, f.name)))


def test_every_stage2_option_is_in_the_cache_key_and_no_retrieval_option_is():
    base = PipelineConfig()
    stage1 = [f for f in dataclasses.fields(base) if f.metadata == STAGE1_ONLY]
    assert {f.name for f in stage1} == {"mode", "retrieval", "retrieval_config", "top_k", "min_confidence",
                                       "max_edges"}
    for f in dataclasses.fields(base):
        other = base.replace(**{f.name: _alternative(base, f)})
        assert getattr(other, f.name) != getattr(base, f.name), f.name
        same_key = other.stage2_key() == base.stage2_key()
        assert same_key == (f in stage1), f"{f.name}: the stage-2 key {'ignores' if same_key else 'depends on'} it"


def test_stage1_only_options_are_not_read_by_stage2():
    """The mark is a promise: the stage-2 code never reads a field marked stage-1 only (else two pipelines that
    differ in it would share a wrong cached estimate)."""
    stage2_source = (ROOT / "peng_geo" / "localise" / "edge.py").read_text()
    for f in dataclasses.fields(PipelineConfig):
        if f.metadata == STAGE1_ONLY:
            assert not re.search(rf"\b(config|cfg)\.{f.name}\b", stage2_source), f.name


def test_the_compass_tolerance_has_one_default():
    from peng_geo.graph.model import CityGraph
    import inspect
    parameter = inspect.signature(CityGraph.edges_compatible_with_heading).parameters["tolerance_deg"]
    assert parameter.default is inspect.Parameter.empty


@pytest.mark.parametrize("name", ["triangulation_max_error_px", "triangulation_min_angle_deg",
                                  "triangulation_min_depth_m", "relative_max_error_px", "relative_prior_weight",
                                  "hloc_partner_heading_deg"])
def test_geometry_thresholds_are_validated(name):
    from peng_geo.errors import PengGeoError
    with pytest.raises(PengGeoError, match=name):
        PipelineConfig().replace(**{name: -1.0})


# ---------------------------------------------------------------- retrieval back ends' typed options
def test_backend_options_become_a_typed_config():
    from peng_geo.retrieval import get_backend
    from peng_geo.retrieval.gnss import GnssConfig
    backend = get_backend("gnss", road_half_width_m=2, max_sigmas=np.int64(4))
    assert backend.config == GnssConfig(max_sigmas=4.0, road_half_width_m=2.0)
    assert type(backend.config.max_sigmas) is float and backend.road_half_width_m == 2.0
    assert get_backend("sameview").config.heading_window_deg == 60.0
    assert get_backend("oracle", recall=0.5).config.to_dict() == {"recall": 0.5, "seed": 0}


@pytest.mark.parametrize("name, options, message", [
    ("gnss", {"sigma": 3}, r"unknown config key\(s\) \['sigma'\].*valid keys: \['max_sigmas', 'road_half_width_m'\]"),
    ("gnss", {"max_sigmas": 0}, "max_sigmas must be a finite number > 0"),
    ("gnss", {"road_half_width_m": float("nan")}, "road_half_width_m must be a finite number >= 0"),
    ("sameview", {"heading_window_deg": 0}, r"heading_window_deg must be a number in \(0, 180\]"),
    ("sameview", {"heading_window_deg": True}, r"heading_window_deg must be a number in \(0, 180\]"),
    ("oracle", {"recall": 1.5}, r"recall must be a number in \[0, 1\]"),
    ("oracle", {"seed": 0.5}, "seed must be an integer"),
    ("crossview", {}, "needs a checkpoint"),
    ("crossview", {"weights": "w.safetensors", "nodes": "some"}, "nodes must be 'primary' or 'all'"),
    ("crossview", {"weights": "w.safetensors", "batch_size": 0}, "batch_size must be a positive integer"),
])
def test_backend_options_are_checked_before_anything_runs(name, options, message):
    from peng_geo.retrieval import RetrievalError, get_backend
    with pytest.raises(RetrievalError, match=message):
        get_backend(name, **options)


# ---------------------------------------------------------------- matchers' typed options
def test_matcher_options_become_a_typed_config():
    import dataclasses as dc
    import json
    import matchers
    from matchers.opencv import ORBConfig, SIFTConfig
    sift = matchers.get_matcher("sift", max_keypoints=np.int64(500), ratio=0.7)
    assert isinstance(sift.config, SIFTConfig) and sift.config.max_keypoints == 500
    assert type(sift.config.max_keypoints) is int and sift.config.ratio == 0.7
    assert sift.config.changed() == {"max_keypoints": 500, "ratio": 0.7}
    assert repr(sift) == "SIFTMatcher(max_keypoints=500, ratio=0.7)"
    plain = json.loads(json.dumps(sift.config.to_dict()))             # what feature caches record: plain data
    assert matchers.get_matcher("sift", **plain).config == sift.config
    with pytest.raises(dc.FrozenInstanceError):
        sift.config.ratio = 0.9
    brute = sift.with_options(matcher="bf")
    assert brute.config.matcher == "bf" and brute.config.ratio == 0.7 and sift.config.matcher == "flann"
    # a subclass redeclares a default without moving the field
    assert ORBConfig().max_keypoints == 5000 and ORBConfig().matcher == "bf" and SIFTConfig().matcher == "flann"
    assert [f.name for f in dc.fields(ORBConfig)][:3] == ["resize_max", "max_keypoints", "matcher"]


@pytest.mark.parametrize("name, options, message", [
    ("sift", {"nfeatures": 10}, r"unknown config key\(s\) \['nfeatures'\] for matcher 'sift'; valid keys: .*'ratio'"),
    ("sift", {"ratio": 1.5}, r"ratio must be a number in \(0.0, 1.0\]"),
    ("sift", {"resize_max": 8}, "resize_max must be None or an integer >= 16"),
    ("orb", {"scale_factor": 1.0}, r"scale_factor must be a number in \(1.0, 4.0\]"),
    ("akaze", {"matcher": "annoy"}, "matcher must be one of"),
])
def test_matcher_options_are_checked_when_built(name, options, message):
    import matchers
    with pytest.raises(matchers.MatcherError, match=message):
        matchers.get_matcher(name, **options)
