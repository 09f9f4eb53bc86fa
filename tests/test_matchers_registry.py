"""matchers.registry: names, config validation, lazy imports, availability reasons, entry-point plug-ins."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import matchers
from matchers import FeatureMatcher, Features, MatcherError, Matches, MatcherUnavailable
from matchers.registry import _unregister

REPO_ROOT = Path(__file__).resolve().parents[1]
PLUGIN_DIR = Path(__file__).resolve().parent / "plugin_fixture"


def test_builtin_names_are_listed() -> None:
    assert {"sift", "rootsift", "orb", "akaze", "loftr", "disk_lightglue", "mast3r"} <= set(matchers.names())


def test_get_matcher_unknown_name_and_bad_config() -> None:
    with pytest.raises(MatcherError, match=r"unknown matcher 'nope'.*sift"):
        matchers.get_matcher("nope")
    with pytest.raises(MatcherError, match=r"unknown config key\(s\) \['max_kp'\].*max_keypoints"):
        matchers.get_matcher("sift", max_kp=10)
    with pytest.raises(MatcherError, match="ratio must be"):
        matchers.get_matcher("sift", ratio=1.5)
    with pytest.raises(MatcherError, match="matcher must be one of"):
        matchers.get_matcher("orb", matcher="kdtree")
    with pytest.raises(MatcherError, match="resize_max"):
        matchers.get_matcher("akaze", resize_max=-3)
    with pytest.raises(MatcherError, match="max_keypoints"):
        matchers.get_matcher("sift", max_keypoints=True)


def test_available_reports_reasons_for_learned_matchers(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # Point every weights lookup at an empty folder, so the report is what a fresh machine sees.
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    for var in ("PENG_GEO_LOFTR_WEIGHTS", "PENG_GEO_DISK_WEIGHTS", "PENG_GEO_LIGHTGLUE_WEIGHTS",
                "PENG_GEO_MAST3R_REPO", "PENG_GEO_MAST3R_CHECKPOINT"):
        monkeypatch.delenv(var, raising=False)
    report = matchers.available()
    for name in ("sift", "rootsift", "orb", "akaze"):
        assert report[name] is True
    for name, words in (("loftr", ["loftr_outdoor.ckpt", "PENG_GEO_LOFTR_WEIGHTS", str(tmp_path / "torch")]),
                        ("disk_lightglue", ["depth-save.pth", "disk_lightglue_v0-1_arxiv.pth", "PENG_GEO_DISK_WEIGHTS"]),
                        ("mast3r", ["PENG_GEO_MAST3R_REPO", "repo_path"])):
        reason = report[name]
        assert isinstance(reason, str), f"{name} should be unavailable here"
        for word in words:
            assert word in reason, f"{name}'s reason should mention {word!r}: {reason}"
    with pytest.raises(MatcherUnavailable, match="loftr_outdoor.ckpt"):
        matchers.get_matcher("loftr")


class _NullMatcher(FeatureMatcher):
    """Matches nothing; used to test run-time registration."""

    def _detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.empty((0, 2)), np.empty((0, 4), np.float32), np.empty(0)

    def _match_descriptors(self, f0: Features, f1: Features) -> tuple[np.ndarray, np.ndarray]:
        raise AssertionError("never called for empty features")


def test_register_decorator_and_duplicates() -> None:
    try:
        matchers.register("null_test")(_NullMatcher)
        matcher = matchers.get_matcher("null_test")
        assert matcher.name == "null_test"
        result = matcher.match(np.zeros((20, 30), np.uint8), np.zeros((20, 30), np.uint8))
        assert len(result) == 0 and set(result.timings) == {"extract_s", "match_s", "total_s"}
        assert "null_test" in matchers.names()

        class Other(_NullMatcher):
            pass

        with pytest.raises(MatcherError, match="already registered"):
            matchers.register("null_test")(Other)
        matchers.register("null_test", replace=True)(Other)
        assert type(matchers.get_matcher("null_test")) is Other
        with pytest.raises(MatcherError, match="Matcher subclass"):
            matchers.register("not_a_matcher")(dict)  # type: ignore[arg-type]
    finally:
        _unregister("null_test")


def test_entry_point_plugin_is_found_and_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    """A real (uninstalled) distribution: plugin_fixture/*.dist-info on sys.path is what importlib.metadata scans."""
    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    try:
        assert {"example_shift", "example_broken"} <= set(matchers.names())
        report = matchers.available()
        assert report["example_shift"] is True
        assert "peng_geo_example_plugin_missing_module" in report["example_broken"]  # broken plug-in: a reason
        matcher = matchers.get_matcher("example_shift", step=8)
        assert type(matcher).__module__ == "peng_geo_example_plugin" and matcher.name == "example_shift"
        rng = np.random.default_rng(3)
        image0 = (rng.random((96, 128)) * 255).astype(np.uint8)
        image1 = np.roll(image0, shift=(5, 7), axis=(0, 1))  # content moves right 7, down 5
        result = matcher.match(image0, image1)
        assert isinstance(result, Matches) and len(result) > 50
        assert np.allclose(np.median(result.keypoints1 - result.keypoints0, axis=0), [7, 5], atol=0.1)
        with pytest.raises(MatcherUnavailable, match="failed to import"):
            matchers.get_matcher("example_broken")
    finally:
        _unregister("example_shift")
        sys.modules.pop("peng_geo_example_plugin", None)
    monkeypatch.undo()  # take the distribution off sys.path again
    assert "example_shift" not in matchers.names()  # gone with its distribution


def _run_python(code: str) -> str:
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_lazy_imports_only_load_the_chosen_matchers_dependencies() -> None:
    out = _run_python(
        "import sys, matchers\n"
        "print('after-import', sorted(m for m in ('cv2', 'torch', 'kornia', 'h5py') if m in sys.modules))\n"
        "matchers.get_matcher('sift')\n"
        "print('after-sift', sorted(m for m in ('cv2', 'torch', 'kornia', 'h5py') if m in sys.modules))\n"
        "matchers.available()\n"
        "print('after-available', sorted(m for m in ('torch', 'kornia') if m in sys.modules))\n")
    assert "after-import []" in out
    assert "after-sift ['cv2']" in out
    assert "after-available []" in out  # availability checks look for files and packages without importing them
