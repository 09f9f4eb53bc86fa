"""matchers.store: hloc-layout HDF5 feature cache: round trip, reruns, hloc files, corruption, atomicity."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

import matchers
from matchers import Features, MatcherError
from matchers.store import FeatureStore, extract_to_store


def _features(n: int, d: int = 128, seed: int = 0, binary: bool = False) -> Features:
    rng = np.random.default_rng(seed)
    descriptors = rng.integers(0, 256, (n, d), dtype=np.uint8) if binary else rng.random((n, d), dtype=np.float32)
    return Features(rng.random((n, 2)) * [470, 312], descriptors, rng.random(n), (471, 313))


def _same(a: Features, b: Features) -> bool:
    return (np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.descriptors, b.descriptors)
            and a.descriptors.dtype == b.descriptors.dtype and np.array_equal(a.scores, b.scores)
            and a.image_size == b.image_size)


def test_round_trip_and_hloc_layout(tmp_path: Path) -> None:
    store = FeatureStore(tmp_path / "features.h5")
    assert store.names() == [] and "x" not in store and len(store) == 0
    float_features, binary_features = _features(50), _features(7, 32, seed=1, binary=True)
    assert store.put("db/0001.jpg", float_features)
    assert store.put_many({"query/q.png": binary_features, "empty.jpg": _features(0)}) == ["query/q.png", "empty.jpg"]
    assert store.names() == ["db/0001.jpg", "empty.jpg", "query/q.png"]
    assert "db/0001.jpg" in store and "db" not in store
    assert _same(store.get("db/0001.jpg"), float_features)
    assert _same(store.get("query/q.png"), binary_features)
    assert len(store.get("empty.jpg")) == 0
    # On disk: hloc's layout, descriptors transposed to (D, N), image_size (w, h).
    with h5py.File(store.path, "r") as handle:
        group = handle["db/0001.jpg"]
        assert group["keypoints"].shape == (50, 2) and group["descriptors"].shape == (128, 50)
        assert group["scores"].shape == (50,) and list(group["image_size"][()]) == [471, 313]
    with pytest.raises(KeyError, match="nope.jpg"):
        store.get("nope.jpg")


def test_rerun_is_a_noop_unless_overwrite(tmp_path: Path) -> None:
    store = FeatureStore(tmp_path / "f.h5")
    first, second = _features(10), _features(12, seed=5)
    assert store.put("a.jpg", first)
    stamp = os.stat(store.path).st_mtime_ns
    assert store.put("a.jpg", second) is False  # skipped: nothing written, file untouched
    assert os.stat(store.path).st_mtime_ns == stamp and _same(store.get("a.jpg"), first)
    assert store.put("a.jpg", second, overwrite=True)
    assert _same(store.get("a.jpg"), second)


def test_reads_a_store_written_by_h5py_in_hloc_layout(tmp_path: Path) -> None:
    """What hloc's extract_features writes (float32, or float16 with as_half; descriptors (D, N))."""
    path = tmp_path / "hloc-features.h5"
    rng = np.random.default_rng(2)
    with h5py.File(path, "w") as handle:
        for name, dtype in (("db/img1.jpg", np.float32), ("db/img2.jpg", np.float16)):
            group = handle.create_group(name)
            group.create_dataset("keypoints", data=(rng.random((30, 2)) * 100).astype(dtype))
            group.create_dataset("descriptors", data=rng.random((256, 30)).astype(dtype))
            group.create_dataset("scores", data=rng.random(30).astype(dtype))
            group.create_dataset("image_size", data=np.array([640, 480]))
    store = FeatureStore(path)
    assert store.names() == ["db/img1.jpg", "db/img2.jpg"]
    for name in store.names():
        features = store.get(name)
        assert features.keypoints.shape == (30, 2) and features.keypoints.dtype == np.float64
        assert features.descriptors.shape == (30, 256) and features.descriptors.dtype == np.float32
        assert features.image_size == (640, 480)
    assert store.metadata("db/img1.jpg") == {"matcher": None, "config": None}


def test_corrupt_or_incomplete_store_gives_clear_errors(tmp_path: Path) -> None:
    path = tmp_path / "broken.h5"
    path.write_bytes(b"this is not an HDF5 file at all")
    store = FeatureStore(path)
    for call in (store.names, lambda: store.get("a"), lambda: store.put("a.jpg", _features(3))):
        with pytest.raises(MatcherError, match=r"broken\.h5 is not a readable HDF5 file"):
            call()
    assert path.read_bytes() == b"this is not an HDF5 file at all"  # never silently replaced

    partial = tmp_path / "partial.h5"
    with h5py.File(partial, "w") as handle:
        handle.create_group("x.jpg").create_dataset("keypoints", data=np.zeros((2, 2)))
    with pytest.raises(MatcherError, match=r"'x.jpg' lacks dataset\(s\) \['descriptors', 'scores', 'image_size'\]"):
        FeatureStore(partial).get("x.jpg")


def test_failed_write_leaves_the_store_unchanged(tmp_path: Path) -> None:
    """A write that fails half-way (h5py refuses the second entry: its group path runs through the first entry's
    'scores' dataset) must leave the previous store intact, without the first new entry, and no temp file."""
    store = FeatureStore(tmp_path / "f.h5")
    store.put("old.jpg", _features(5))
    before = store.path.read_bytes()
    with pytest.raises(MatcherError, match=r"writing 'new.jpg/scores/x.jpg' .* the store is unchanged"):
        store.put_many({"new.jpg": _features(4), "new.jpg/scores/x.jpg": _features(3)})
    assert store.path.read_bytes() == before and store.names() == ["old.jpg"]
    assert [p.name for p in tmp_path.iterdir()] == ["f.h5"]


def test_bad_names_are_refused(tmp_path: Path) -> None:
    store = FeatureStore(tmp_path / "f.h5")
    for name in ("", "/abs.jpg", "a//b.jpg", "../up.jpg", "dir/", "x/keypoints"):
        with pytest.raises(MatcherError, match="name"):
            store.put(name, _features(1))
    with pytest.raises(MatcherError, match="matchers.Features"):
        store.put("a.jpg", "nope")  # type: ignore[arg-type]


def test_extract_to_store_caches_and_refuses_stale_entries(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    images_dir = tmp_path / "images"
    (images_dir / "db").mkdir(parents=True)
    for name in ("db/a.png", "db/b.png"):
        texture = cv2.GaussianBlur((rng.random((90, 120)) * 255).astype(np.uint8), (0, 0), 1.5)
        cv2.imwrite(str(images_dir / name), texture)
    sift = matchers.get_matcher("sift", max_keypoints=200)
    store_path = tmp_path / "features-sift.h5"
    report = extract_to_store(sift, ["db/a.png", "db/b.png"], store_path, image_root=images_dir, commit_every=1)
    assert report == {"extracted": ["db/a.png", "db/b.png"], "skipped": []}
    store = FeatureStore(store_path)
    assert _same(store.get("db/a.png"), sift.extract(images_dir / "db/a.png"))
    assert store.metadata("db/a.png")["matcher"] == "sift"
    again = extract_to_store(sift, ["db/a.png", "db/b.png"], store, image_root=images_dir)
    assert again == {"extracted": [], "skipped": ["db/a.png", "db/b.png"]}
    # Cached features feed match_features directly.
    matches = sift.match_features(store.get("db/a.png"), store.get("db/b.png"))
    assert isinstance(matches, matchers.Matches)
    with pytest.raises(MatcherError, match="from matcher 'sift' with config"):
        extract_to_store(matchers.get_matcher("sift", max_keypoints=100), ["db/a.png"], store, image_root=images_dir)
    with pytest.raises(MatcherError, match=r"missing\.png does not exist"):
        extract_to_store(sift, ["db/missing.png"], store, image_root=images_dir)
    # In-memory images by name work too.
    report = extract_to_store(sift, {"mem/x.png": np.zeros((40, 40), np.uint8)}, store)
    assert report["extracted"] == ["mem/x.png"] and len(store.get("mem/x.png")) == 0
