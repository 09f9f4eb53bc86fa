"""kornia matchers: the real weight-loading and inference paths, on checkpoints generated here (random weights).

No network: each test builds the kornia network with random initialisation, saves its state dict the way the
released checkpoints are laid out, and points the matcher at that file (config, env var, or torch hub cache).
Random weights cannot show match *quality*; what is checked is loading, shapes, validation, and that coordinates
come back in the original frame (LoFTR's image-0 grid and DISK's integer pixels, mapped through the resize).
"""
from __future__ import annotations

from pathlib import Path

import kornia.feature as KF  # required dependencies (setup.cfg): a broken install must fail here, not skip
import numpy as np
import pytest
import torch

import matchers
from matchers import MatcherError, MatcherUnavailable, plan_resize
from matchers.kornia_matchers import DISK_WEIGHTS, LIGHTGLUE_DISK_WEIGHTS, LOFTR_WEIGHTS, _rename_lightglue_keys

H0, W0 = 313, 471  # odd sizes
H1, W1 = 240, 320


def _images() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    return (rng.integers(0, 256, (H0, W0, 3), dtype=np.uint8), rng.integers(0, 256, (H1, W1), dtype=np.uint8))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Random-init checkpoints in the released files' layouts: LoFTR {'state_dict': ...}, DISK {'extractor': ...},
    LightGlue a bare dict with cvg/LightGlue's old layer names."""
    folder = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    paths = {"loftr": folder / "loftr.ckpt", "disk": folder / "disk.pth", "lightglue": folder / "lightglue.pth"}
    torch.save({"state_dict": KF.LoFTR(pretrained=None).state_dict()}, paths["loftr"])
    torch.save({"extractor": KF.DISK().state_dict()}, paths["disk"])
    lightglue = KF.LightGlue(features=None, input_dim=128).state_dict()
    old_names = {}
    for key, value in lightglue.items():
        for i in range(9):
            for kind in ("self_attn", "cross_attn"):
                key = key.replace(f"transformers.{i}.{kind}.", f"{kind}.{i}.")
        old_names[key] = value
    old_names.pop("confidence_thresholds")  # derived from the config, absent from released files
    torch.save(old_names, paths["lightglue"])
    return paths


def test_cache_file_names_match_installed_kornia() -> None:
    from kornia.feature.disk import disk as disk_module
    from kornia.feature.loftr import loftr as loftr_module

    for name, spec in LOFTR_WEIGHTS.items():
        assert Path(loftr_module.urls[name][0]).name == spec.cache_name
    for name, spec in DISK_WEIGHTS.items():
        assert Path(disk_module.urls[name][0]).name == spec.cache_name
    version = KF.LightGlue.version
    assert LIGHTGLUE_DISK_WEIGHTS.cache_name == f"disk_lightglue_{version}.pth".replace(".", "-").replace("-pth",
                                                                                                          ".pth")


def test_loftr_runs_from_a_local_checkpoint_and_maps_back(checkpoints: dict[str, Path]) -> None:
    loftr = matchers.get_matcher("loftr", weights=checkpoints["loftr"], resize_max=160, match_threshold=0.0,
                                 device="cpu")
    image0, image1 = _images()
    result = loftr.match(image0, image1)
    print("loftr matches with random weights:", len(result))
    assert len(result) >= 1 and set(result.timings) == {"preprocess_s", "match_s", "total_s"}
    assert np.all((result.keypoints0 >= -0.5) & (result.keypoints0 <= [W0 - 0.5, H0 - 0.5]))
    assert np.all((result.keypoints1 >= -0.5) & (result.keypoints1 <= [W1 - 0.5, H1 - 0.5]))
    # Image-0 matches sit on LoFTR's 8-pixel coarse grid of the network input: map back and check.
    plan = plan_resize(W0, H0, 160, multiple=8)
    assert plan.new_size == (160, 104)
    grid = (plan.to_resized(result.keypoints0) + 0.5) / 8
    assert np.allclose(grid, np.round(grid), atol=1e-6)


def test_loftr_weights_from_env_var_and_hub_cache(checkpoints: dict[str, Path], tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.delenv("PENG_GEO_LOFTR_WEIGHTS", raising=False)
    assert "loftr_outdoor.ckpt" in matchers.available()["loftr"]
    monkeypatch.setenv("PENG_GEO_LOFTR_WEIGHTS", str(tmp_path / "missing.ckpt"))
    assert "PENG_GEO_LOFTR_WEIGHTS" in matchers.available()["loftr"]  # a set-but-wrong env var is named
    monkeypatch.setenv("PENG_GEO_LOFTR_WEIGHTS", str(checkpoints["loftr"]))
    assert matchers.available()["loftr"] is True
    monkeypatch.delenv("PENG_GEO_LOFTR_WEIGHTS")
    cache = tmp_path / "torch" / "hub" / "checkpoints"
    cache.mkdir(parents=True)
    (cache / "loftr_indoor.ckpt").symlink_to(checkpoints["loftr"])
    assert isinstance(matchers.available()["loftr"], str)  # outdoor is the default, still absent
    loftr = matchers.get_matcher("loftr", pretrained="indoor", resize_max=64, device="cpu")
    assert loftr.match(*_images()).keypoints0.shape[1] == 2


def test_wrong_or_corrupt_checkpoints_are_reported(checkpoints: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(MatcherUnavailable, match=r"does not fit LoFTR"):
        matchers.get_matcher("loftr", weights=checkpoints["lightglue"], device="cpu")
    with pytest.raises(MatcherUnavailable, match=r"disk\.pth holds no state dict"):  # nested under 'extractor'
        matchers.get_matcher("loftr", weights=checkpoints["disk"], device="cpu")
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(MatcherUnavailable, match=r"cannot read weights file .*garbage\.ckpt"):
        matchers.get_matcher("loftr", weights=garbage, device="cpu")
    with pytest.raises(MatcherUnavailable, match=r"config weights='.*nowhere.ckpt' is not a file"):
        matchers.get_matcher("loftr", weights=tmp_path / "nowhere.ckpt")
    with pytest.raises(MatcherError, match="pretrained must be one of"):
        matchers.get_matcher("loftr", pretrained="satellite")
    with pytest.raises(MatcherError, match="match_threshold"):
        matchers.get_matcher("loftr", weights=checkpoints["loftr"], match_threshold=2.0)


def test_disk_lightglue_runs_from_local_checkpoints(checkpoints: dict[str, Path]) -> None:
    matcher = matchers.get_matcher("disk_lightglue", disk_weights=checkpoints["disk"],
                                   lightglue_weights=checkpoints["lightglue"], resize_max=160, max_keypoints=96,
                                   match_threshold=0.0, device="cpu")
    image0, image1 = _images()
    features = matcher.extract(image0)
    assert features.image_size == (W0, H0) and features.descriptors.shape == (len(features), 128)
    assert 0 < len(features) <= 96
    # DISK keypoints are integer pixels of the resized image: mapped back, they land on that grid exactly.
    resized = plan_resize(W0, H0, 160).to_resized(features.keypoints)
    assert np.allclose(resized, np.round(resized), atol=1e-6)
    result = matcher.match(image0, image1)
    print("disk_lightglue matches with random weights:", len(result))
    assert set(result.timings) == {"extract_s", "match_s", "total_s"} and result.indices is not None
    if len(result):
        assert np.all((result.keypoints1 >= -0.5) & (result.keypoints1 <= [W1 - 0.5, H1 - 0.5]))
    with pytest.raises(MatcherError, match="128-D DISK descriptors"):
        orb_features = matchers.get_matcher("orb").extract(image0)
        matcher.match_features(orb_features, orb_features)


@pytest.mark.parametrize("shape", [(1, 1), (7, 9), (16, 16, 3)])
def test_tiny_images_give_zero_matches_not_crashes(checkpoints: dict[str, Path], shape: tuple[int, ...]) -> None:
    # DISK's instance norm raised "Expected more than 1 spatial element" on images of at most 16 x 16 pixels.
    tiny = np.random.default_rng(1).integers(0, 256, shape, dtype=np.uint8)
    disk = matchers.get_matcher("disk_lightglue", disk_weights=checkpoints["disk"],
                                lightglue_weights=checkpoints["lightglue"], device="cpu")
    assert len(disk.extract(tiny)) == 0 and len(disk.match(tiny, _images()[1])) == 0
    loftr = matchers.get_matcher("loftr", weights=checkpoints["loftr"], device="cpu")
    result = loftr.match(tiny, tiny)  # upscaled to LoFTR's 8-pixel stride: runs, in-frame coordinates
    height, width = shape[:2]
    assert np.all((result.keypoints0 >= -0.5) & (result.keypoints0 <= [width - 0.5, height - 0.5]))


def test_disk_lightglue_reports_each_missing_file(checkpoints: dict[str, Path], tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.delenv("PENG_GEO_DISK_WEIGHTS", raising=False)
    monkeypatch.delenv("PENG_GEO_LIGHTGLUE_WEIGHTS", raising=False)
    with pytest.raises(MatcherUnavailable, match="disk_lightglue_v0-1_arxiv.pth") as info:
        matchers.get_matcher("disk_lightglue", disk_weights=checkpoints["disk"])
    assert "depth-save.pth" not in str(info.value)  # only what is actually missing
    monkeypatch.setenv("PENG_GEO_LIGHTGLUE_WEIGHTS", str(checkpoints["lightglue"]))
    with pytest.raises(MatcherUnavailable, match="depth-save.pth"):
        matchers.get_matcher("disk_lightglue")
    with pytest.raises(MatcherUnavailable, match="does not fit DISK"):
        matchers.get_matcher("disk_lightglue", disk_weights=checkpoints["lightglue"], device="cpu")


def test_lightglue_key_renaming_is_idempotent() -> None:
    new = {"transformers.3.self_attn.Wqkv.weight": 1, "log_assignment.0.x": 2}
    old = {"self_attn.3.Wqkv.weight": 1, "log_assignment.0.x": 2}
    assert _rename_lightglue_keys(old, 9) == new and _rename_lightglue_keys(new, 9) == new
