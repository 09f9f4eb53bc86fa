"""Atomic writes: a failure mid-write leaves the old file (or none) and no temp file behind."""
import importlib
import json

import pytest

from peng_geo import fileio


def test_atomic_write_replaces_whole_file(tmp_path):
    path = tmp_path / "sub" / "a.json"
    fileio.atomic_write_json(path, {"x": 1})
    fileio.atomic_write_json(path, {"x": 2}, indent=1)
    assert json.loads(path.read_text()) == {"x": 2}
    assert [p.name for p in path.parent.iterdir()] == ["a.json"]


def test_failure_mid_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "a.bin"
    fileio.atomic_write_bytes(path, b"old contents")

    def crash(*args, **kwargs):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(fileio.os, "fsync", crash)
    with pytest.raises(OSError, match="disk full"):
        fileio.atomic_write_bytes(path, b"new contents that never land")
    assert path.read_bytes() == b"old contents"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_written_files_get_the_usual_permissions(tmp_path):
    import os
    import stat

    path = fileio.atomic_write_bytes(tmp_path / "a.bin", b"x")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask


# ---------------------------------------------------------------------------------------------- the one atomic writer
def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_concurrent_writers_of_one_path_never_share_a_temp_file(tmp_path):
    """Two writers inside ``atomic_path`` at the same time get different temp files; each rename is whole, the last
    one wins, and nothing is left behind."""
    import threading

    path = tmp_path / "node.h5"
    both_inside = threading.Barrier(2, timeout=10)
    temps, errors = {}, []

    def writer(tag: str, payload: bytes) -> None:
        try:
            with fileio.atomic_path(path) as tmp:
                assert not tmp.exists() and tmp.parent.parent == tmp_path
                temps[tag] = tmp
                with open(tmp, "wb") as fh:
                    fh.write(payload[: len(payload) // 2])
                    both_inside.wait()               # both are half-way through their files now
                    fh.write(payload[len(payload) // 2:])
        except BaseException as exc:                 # pragma: no cover - reported below
            errors.append(exc)

    payloads = {"a": b"A" * 100_000, "b": b"B" * 100_000}
    threads = [threading.Thread(target=writer, args=item) for item in payloads.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert temps["a"] != temps["b"] and temps["a"].parent != temps["b"].parent
    assert path.read_bytes() in payloads.values()
    assert _leftovers(tmp_path) == []


def test_a_failing_writer_leaves_the_old_content_and_no_temp_file(tmp_path):
    path = tmp_path / "a.csv"
    fileio.atomic_write_bytes(path, b"old\n")
    with pytest.raises(RuntimeError, match="half-way"):
        with fileio.atomic_path(path) as tmp:
            tmp.write_bytes(b"new, but")
            raise RuntimeError("crashed half-way")
    assert path.read_bytes() == b"old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["a.csv"]
    with pytest.raises(FileNotFoundError, match="wrote no file"):   # a block that writes nothing publishes nothing
        with fileio.atomic_path(path):
            pass
    assert path.read_bytes() == b"old\n" and [p.name for p in tmp_path.iterdir()] == ["a.csv"]


def test_the_precompute_node_file_is_written_through_the_helper(tmp_path, monkeypatch):
    """compute_node publishes views/<node>.h5 with fileio.atomic_path (no fixed ``.partial`` name of its own)."""
    from types import SimpleNamespace

    import numpy as np

    from matchers import FeatureStore, Features, MatcherConfig
    from solvers import Pose

    precompute = importlib.import_module("peng_geo.references.precompute")   # (the package exports a function so named)
    node_file = tmp_path / "views" / "n0.h5"
    view = SimpleNamespace(name="n0@h0", is_crop=False, heading_deg=0.0, distortion=(0.0, 0.0),
                           camera=SimpleNamespace(to_dict=lambda: {"w": 64}), pose=Pose(np.eye(3), np.zeros(3)))
    store = SimpleNamespace(street_image_path=lambda node: tmp_path / "n0.jpg", node_file=lambda node: node_file,
                            crop_file=lambda name: tmp_path / "crops" / f"{name}.jpg",
                            graph=SimpleNamespace(node_ids=["n0"], yaw_deg=[0.0]),
                            config=SimpleNamespace(views=SimpleNamespace()))
    feats = Features(np.array([[1.0, 2.0]]), np.ones((1, 4), np.float32), np.array([0.5]), (64, 48))
    matcher = SimpleNamespace(name="fake", config=MatcherConfig(), extract=lambda image: feats)
    monkeypatch.setattr(precompute, "load_image", lambda path: np.zeros((48, 64, 3), np.uint8))
    monkeypatch.setattr(precompute, "views_of_node", lambda graph, node, opts, size: [view])
    monkeypatch.setattr(precompute, "save_image", lambda path, image, jpeg_quality=90: None)
    published = []
    real = fileio.atomic_path

    def spy(path):
        published.append(path)
        return real(path)

    monkeypatch.setattr(precompute, "atomic_path", spy)
    precompute.compute_node(store, matcher, 0)
    assert published == [node_file]
    assert FeatureStore(node_file).names() == ["h0"]
    assert _leftovers(node_file.parent) == []
