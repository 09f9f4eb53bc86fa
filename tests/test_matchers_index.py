"""matchers.FeatureIndex: one search matching a query to several references, on descriptors whose true
correspondences are planted (known), and against the exact pairwise matcher."""
from __future__ import annotations

import numpy as np
import pytest

import matchers
from matchers import FeatureIndex, Features, MatcherError


def _features(descriptors: np.ndarray, rng: np.random.Generator) -> Features:
    n = len(descriptors)
    return Features(rng.uniform(0, 600, (n, 2)), descriptors, np.ones(n), (640, 480))


def _unit(rng: np.random.Generator, n: int, d: int = 128) -> np.ndarray:
    x = rng.normal(size=(n, d))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


@pytest.fixture
def planted():
    """Three references of 400 random descriptors; the query holds 60 noisy copies of each reference's first 60
    (truth: query 60 v + i <-> reference v feature i) and 100 unrelated descriptors."""
    rng = np.random.default_rng(3)
    refs = [_unit(rng, 400) for _ in range(3)]
    copies = [r[:60] + rng.normal(scale=0.01, size=(60, 128)).astype(np.float32) for r in refs]
    query = np.concatenate([*copies, _unit(rng, 100)])
    return [_features(r, rng) for r in refs], _features(query, rng)


def test_planted_correspondences_are_found_in_the_right_reference(planted):
    refs, query = planted
    index = FeatureIndex(refs)
    per_ref, seconds = index.match(query)
    assert len(per_ref) == 3 and seconds > 0
    for v, m in enumerate(per_ref):
        truth = {(60 * v + i, i) for i in range(60)}
        found = {tuple(p) for p in m.indices.tolist()}
        assert len(found & truth) >= 57                      # approximate search: nearly every planted pair
        assert found <= truth | {(q, r) for q, r in found if q >= 180}  # no planted query lands elsewhere
        assert len([q for q, _ in found if q >= 180]) <= 3   # unrelated descriptors fail the ratio test
        np.testing.assert_allclose(m.keypoints0, query.keypoints[m.indices[:, 0]])
        np.testing.assert_allclose(m.keypoints1, refs[v].keypoints[m.indices[:, 1]])
        assert np.all((m.scores > 0.2) & (m.scores <= 1.0))  # planted pairs: clear ratio margins


def test_agrees_with_the_exact_pairwise_matcher():
    """Clustered descriptors (ambiguous neighbours, like repeated texture): the index's matches per reference are
    nearly those of brute force + ratio test, on the same features."""
    rng = np.random.default_rng(5)
    centres = _unit(rng, 40)
    refs = []
    for _ in range(2):
        d = centres[rng.integers(0, 40, 500)] + rng.normal(scale=0.06, size=(500, 128)).astype(np.float32)
        refs.append(_features(d.astype(np.float32), rng))
    query = _features(np.concatenate([refs[0].descriptors[:200], refs[1].descriptors[:200]])
                      + rng.normal(scale=0.01, size=(400, 128)).astype(np.float32), rng)
    exact = matchers.get_matcher("sift", matcher="bf", ratio=0.8, mutual=False)
    per_ref, _ = FeatureIndex(refs, checks=256).match(query)
    for v, m in enumerate(per_ref):
        pairwise = {tuple(p) for p in exact.match_features(query, refs[v]).indices.tolist()}
        found = {tuple(p) for p in m.indices.tolist()}
        assert len(found & pairwise) >= 0.9 * len(found)     # the single search is no looser than the exact rule
        assert len(found & pairwise) >= 0.8 * len(pairwise)


def test_one_to_one_keeps_the_closest_query_feature():
    rng = np.random.default_rng(0)
    ref = _unit(rng, 50)
    near, far = ref[7] + 0.001, ref[7] + 0.02
    query = _features(np.stack([far, near]).astype(np.float32), rng)
    per_ref, _ = FeatureIndex([_features(ref, rng)]).match(query)
    assert per_ref[0].indices.tolist() == [[1, 7]]


def test_ratio_test_is_applied_within_each_reference():
    """A descriptor with a near twin in another reference is still unambiguous in its own."""
    rng = np.random.default_rng(1)
    a, b = _unit(rng, 30), _unit(rng, 30)
    b[0] = a[0] + 0.002                                      # the twin
    query = _features((a[:1] + 0.001).astype(np.float32), rng)
    per_ref, _ = FeatureIndex([_features(a, rng), _features(b, rng)]).match(query)
    assert per_ref[0].indices.tolist() == [[0, 0]] and per_ref[1].indices.tolist() == [[0, 0]]
    e = 0.01 * _unit(rng, 1)[0]                               # two features as close to the query in ONE image
    ambiguous = _features(np.stack([query.descriptors[0] + e, query.descriptors[0] - e]), rng)
    per_ref, _ = FeatureIndex([ambiguous]).match(query)
    assert len(per_ref[0]) == 0


def test_binary_descriptors_use_hamming_lsh():
    rng = np.random.default_rng(2)
    refs = [rng.integers(0, 256, (300, 32), dtype=np.uint8) for _ in range(2)]
    bits = np.unpackbits(refs[1][:40], axis=1)
    flip = rng.random(bits.shape) < 0.03                     # ~8 of 256 bits differ
    query = _features(np.packbits(bits ^ flip, axis=1), rng)
    per_ref, _ = FeatureIndex([_features(r, rng) for r in refs]).match(query)
    found = {tuple(p) for p in per_ref[1].indices.tolist()}
    assert len(found & {(i, i) for i in range(40)}) >= 34
    assert len(per_ref[0]) <= 2


def test_empty_images_and_repeatability(planted):
    refs, query = planted
    rng = np.random.default_rng(4)
    empty = _features(np.zeros((0, 128), np.float32), rng)
    per_ref, _ = FeatureIndex([refs[0], empty]).match(query)
    assert len(per_ref[1]) == 0 and len(per_ref[0]) >= 57
    nothing, _ = FeatureIndex([empty]).match(query)
    assert len(nothing[0]) == 0
    again, _ = FeatureIndex([refs[0], empty]).match(query)
    np.testing.assert_array_equal(again[0].indices, per_ref[0].indices)


def test_bad_inputs_name_the_problem(planted):
    refs, query = planted
    rng = np.random.default_rng(6)
    with pytest.raises(MatcherError, match="at least one"):
        FeatureIndex([])
    with pytest.raises(MatcherError, match="features\\[1\\] must be a matchers.Features"):
        FeatureIndex([refs[0], "image.png"])
    with pytest.raises(MatcherError, match="widths"):
        FeatureIndex([refs[0], _features(_unit(rng, 10, 64), rng)])
    with pytest.raises(MatcherError, match="binary and float"):
        FeatureIndex([refs[0], _features(rng.integers(0, 256, (10, 128), dtype=np.uint8), rng)])
    with pytest.raises(MatcherError, match="checks"):
        FeatureIndex(refs, checks=0)
    index = FeatureIndex(refs)
    with pytest.raises(MatcherError, match=r"shape \(Q, 128\)"):
        index.match(_features(_unit(rng, 5, 64), rng))
    with pytest.raises(MatcherError, match="ratio"):
        index.match(query, ratio=1.5)
    with pytest.raises(MatcherError, match="different matchers"):
        index.match(_features(rng.integers(0, 256, (5, 128), dtype=np.uint8), rng))


def test_ratio_bound_is_conservative_when_the_second_neighbour_is_not_fetched():
    """Query q; reference A has one feature 0.1 away (the rest ~1.4: unambiguous), reference B two at 0.05 and
    0.06. With 3 neighbours A's second is not fetched and the farthest found (A's own 0.1) bounds it: rejected;
    with 4 it is fetched and the exact ratio (~0.07) passes."""
    rng = np.random.default_rng(7)
    q = _unit(rng, 1)[0]
    step = _unit(rng, 3)
    a = np.concatenate([(q + 0.1 * step[0])[None], _unit(rng, 20)])
    b = np.concatenate([(q + 0.05 * step[1])[None], (q + 0.06 * step[2])[None], _unit(rng, 20)])
    index = FeatureIndex([_features(a.astype(np.float32), rng), _features(b.astype(np.float32), rng)], checks=512)
    query = _features(q[None].astype(np.float32), rng)
    assert len(index.match(query, neighbours=3)[0][0]) == 0
    assert index.match(query, neighbours=4)[0][0].indices.tolist() == [[0, 0]]
    assert len(index.match(query, neighbours=4)[0][1]) == 0   # B is ambiguous (0.05 / 0.06)
