"""matchers.mast3r: only what runs without a MASt3R checkout: availability reasons, config validation, the safe
architecture-string parser and the preprocessing transform. (Inference itself needs the user's clone + weights.)"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import matchers
from matchers import MatcherError, MatcherUnavailable
from matchers.mast3r import MASt3RMatcher, parse_model_spec, plan_network_input

# The architecture string stored in the released checkpoint's args.model (from naver/mast3r's README).
RELEASED_SPEC = ("AsymmetricMASt3R(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
                 "head_type='catmlp+dpt', output_mode='pts3d+desc24', depth_mode=('exp', -inf, inf), "
                 "conf_mode=('exp', 1, inf), enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, "
                 "dec_depth=12, dec_num_heads=12, two_confs=True)")


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    monkeypatch.delenv("PENG_GEO_MAST3R_REPO", raising=False)
    monkeypatch.delenv("PENG_GEO_MAST3R_CHECKPOINT", raising=False)
    return monkeypatch


def test_unavailable_without_checkout_says_what_to_do(clean_env: pytest.MonkeyPatch) -> None:
    reason = matchers.available()["mast3r"]
    assert isinstance(reason, str)
    assert "git clone --recursive https://github.com/naver/mast3r" in reason and "PENG_GEO_MAST3R_REPO" in reason
    assert "PENG_GEO_MAST3R_CHECKPOINT" in reason and "checkpoint=" in reason
    with pytest.raises(MatcherUnavailable, match="no MASt3R checkout"):
        matchers.get_matcher("mast3r")


def test_reasons_name_the_broken_part_of_a_checkout(clean_env: pytest.MonkeyPatch, tmp_path: Path) -> None:
    not_a_repo = tmp_path / "empty"
    not_a_repo.mkdir()
    assert "not a MASt3R checkout" in MASt3RMatcher.availability(repo_path=not_a_repo)
    repo = tmp_path / "mast3r"
    (repo / "mast3r").mkdir(parents=True)
    (repo / "mast3r" / "model.py").write_text("# placeholder\n")
    assert "git submodule update --init --recursive" in MASt3RMatcher.availability(repo_path=repo)
    (repo / "dust3r" / "dust3r").mkdir(parents=True)
    clean_env.setenv("PENG_GEO_MAST3R_REPO", str(repo))
    clean_env.setenv("PENG_GEO_MAST3R_CHECKPOINT", str(tmp_path / "none.pth"))
    reason = MASt3RMatcher.availability()
    assert "checkout" not in reason  # the repo is fine now
    assert "env var PENG_GEO_MAST3R_CHECKPOINT=" in reason and "none.pth' is not a file" in reason


def test_config_validation(clean_env: pytest.MonkeyPatch) -> None:
    for bad, message in ((dict(image_size=500), "multiple of 16"), (dict(subsample=0), "subsample"),
                         (dict(repo_path=3), "repo_path must be a path"), (dict(max_matches=-1), "max_matches"),
                         (dict(weights="x"), "unknown config key"), (dict(resize_max=640), "set image_size")):
        with pytest.raises(MatcherError, match=message):
            MASt3RMatcher(**bad)


def test_parse_model_spec_accepts_the_released_string_and_nothing_executable() -> None:
    name, kwargs = parse_model_spec(RELEASED_SPEC)
    assert name == "AsymmetricMASt3R" and kwargs["img_size"] == (512, 512)
    assert kwargs["depth_mode"] == ("exp", -float("inf"), float("inf")) and kwargs["two_confs"] is True
    for hostile in ("__import__('os').system('true')", "AsymmetricMASt3R(x=open('f'))",
                    "AsymmetricMASt3R(x=os.environ)", "AsymmetricMASt3R(1, 2)", "AsymmetricMASt3R(**d)",
                    "AsymmetricMASt3R(x=-'a')", "not python ("):
        with pytest.raises(MatcherError, match="MASt3R model spec"):
            parse_model_spec(hostile)


@pytest.mark.parametrize("width, height", [(471, 313), (313, 471), (1536, 1024), (640, 480)])
def test_network_input_plan_maps_pixels_back(width: int, height: int) -> None:
    plan, (left, top, crop_w, crop_h) = plan_network_input(width, height, 512)
    assert max(plan.new_size) == 512 and crop_w % 16 == 0 and crop_h % 16 == 0
    assert 0 <= left <= 15 and 0 <= top <= 15
    # A network pixel maps back to the original through the crop offset and the resize; the crop's centre lands on
    # the image centre within one resized pixel (a centred crop).
    centre = plan.to_original(np.array([[(crop_w - 1) / 2 + left, (crop_h - 1) / 2 + top]]))[0]
    assert np.allclose(centre, [(width - 1) / 2, (height - 1) / 2], atol=1.0 / min(plan.scale))
