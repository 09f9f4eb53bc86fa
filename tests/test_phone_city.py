"""The ``phone`` difficulty: phone-quality reference metadata on a photo city (5 m GNSS correlated along each
capture pass, 10 % of the headings flipped by 180 deg, realistic compass, attitude and queries), against the
manifest's exact truth."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from peng_geo.errors import SynthError
from peng_geo.geo import wrap_deg
from peng_geo.synth import DIFFICULTIES, PhotoOptions, generate_city, load_synth_city
from peng_geo.synth.dataset import make_plan
from peng_geo.synth.photos import capture_passes

SEED = 0


@pytest.fixture(scope="module")
def phone_dir(tmp_path_factory):
    """The tiny preset as a phone city (141 photos 5 m apart), small photos and no queries: the metadata is what is
    tested, not the pixels."""
    out = tmp_path_factory.mktemp("synth-phone") / "tiny-phone"
    generate_city(out, preset="tiny", seed=SEED, difficulty_name="phone", workers=2, progress=False, n_queries=0,
                  reference_photos=PhotoOptions(size=(160, 120), keep_panoramas=False))
    return out


def _position_errors(city) -> np.ndarray:
    """Stored (graph.json) minus true (manifest) position of every node, (N, 2) east/north metres."""
    true_xy = np.array([n.pose.center[:2] for n in city.nodes])
    return city.graph.xy - true_xy


def test_stored_positions_carry_5_m_errors_correlated_along_each_capture_pass(phone_dir):
    city = load_synth_city(phone_dir)
    err = _position_errors(city)
    assert city.reference_photos and city.graph.num_nodes == 141
    rms = np.sqrt(np.mean(err ** 2, axis=0))                 # per axis; the errors have zero mean by construction
    assert np.all((3.75 < rms) & (rms < 6.25)), rms
    # consecutive photos of one pass (10 m apart: each pass takes every other photo) share most of their error
    plan = make_plan("tiny", SEED, "phone", n_queries=0)
    passes = capture_passes(plan.graph, SEED)
    for p in passes:        # the passes are those the photos were drawn for: each photo's travel direction
        for node, along in zip(p.nodes, p.along_m):
            travel = plan.graph.edge_direction_deg(p.edge, along) + (0.0 if p.forward else 180.0)
            assert abs(wrap_deg(plan.photos[node].road_deg - travel)) < 1e-6
        assert np.all(np.diff(p.along_m) > 0) == p.forward        # in capture order
    pairs = np.array([(a, b) for p in passes for a, b in zip(p.nodes[:-1], p.nodes[1:])])
    assert len(pairs) > 80
    corr = np.corrcoef(err[pairs[:, 0]].ravel(), err[pairs[:, 1]].ravel())[0, 1]
    assert corr > 0.6, corr                                   # measured 0.82 (the model: exp(-10 / 47.5) = 0.81)
    # the manifest's recorded errors are these
    manifest = json.loads((phone_dir / "manifest.json").read_text())
    recorded = np.array([[n["error"]["east_m"], n["error"]["north_m"]] for n in manifest["nodes"]])
    assert np.allclose(recorded, err, atol=1e-6)


def test_ten_percent_of_headings_are_flipped_and_the_manifest_says_which(phone_dir):
    city = load_synth_city(phone_dir)
    n = city.graph.num_nodes
    flagged = np.array([node.heading_flipped for node in city.nodes])
    assert flagged.dtype == bool and flagged.sum() == round(0.1 * n)            # 14 of 141
    stored = np.array([node.stored_yaw_deg for node in city.nodes])
    assert np.allclose(stored, city.graph.yaw_deg)
    off = np.abs(wrap_deg(stored - np.array([node.yaw_deg for node in city.nodes])))
    assert np.array_equal(off > 150.0, flagged)
    # the others carry realistic's compass noise (2 deg), the photos' stored attitude realistic's 1 deg
    assert 1.0 < np.std(wrap_deg(stored - np.array([nd.yaw_deg for nd in city.nodes]))[~flagged]) < 3.5
    pitch_err = np.array([nd.stored_pitch_deg - nd.pitch_deg for nd in city.nodes])
    assert 0.6 < np.std(pitch_err) < 1.5


def test_phone_implies_reference_photos_and_keeps_realistic_queries():
    phone, realistic = DIFFICULTIES["phone"], DIFFICULTIES["realistic"]
    metadata = {"name", "gnss_sigma_m", "gnss_corr_m", "reference_photos", "gnss_per_pass", "yaw_corr_m",
                "heading_flip_fraction"}
    for f in dataclasses.fields(phone):
        if f.name not in metadata:
            assert getattr(phone, f.name) == getattr(realistic, f.name), f.name
    assert phone.yaw_sigma_deg == realistic.yaw_sigma_deg and phone.yaw_correlation_m == 120.0
    assert np.isclose(np.exp(-5.0 / phone.gnss_corr_m), 0.9)
    plan = make_plan("tiny", SEED, "phone", n_queries=2)                 # reference_photos not asked for
    assert plan.photos is not None and plan.config["reference_photos"]["attitude_sigma_deg"] == 1.0
    assert all(s.startswith("photos/") for s in plan.stored.street_images)
    # the other difficulties' manifests do not change: no phone fields in their spec, no flags
    assert "heading_flip_fraction" not in realistic.to_dict() and "heading_flip_fraction" in phone.to_dict()
    assert make_plan("tiny", SEED, "realistic", n_queries=0, reference_photos=True).heading_flipped is None


def test_the_cli_offers_phone(phone_dir, capsys):
    from peng_geo.cli import main
    # the folder holds a phone city with small photos: the CLI's phone city (default photos) is "another city",
    # which it can only say after accepting --difficulty phone and making it a photo city
    assert main(["synth", "--preset", "tiny", "--seed", str(SEED), "--out", str(phone_dir), "--difficulty",
                 "phone", "--queries", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "other settings (reference_photos differ)" in err
    with pytest.raises(SynthError, match="unknown difficulty"):
        make_plan("tiny", SEED, "phones")
