"""``mast3r``: an adapter to a user's MASt3R checkout (naver/mast3r, with its dust3r submodule) and checkpoint.

MASt3R is CC BY-NC-SA (non-commercial), so peng-geo neither vendors nor downloads it. Point the adapter at a clone
(``repo_path=`` or ``PENG_GEO_MAST3R_REPO``; cloned with ``--recursive`` so that ``dust3r/dust3r`` exists) and at a
local ``.pth`` checkpoint (``checkpoint=`` or ``PENG_GEO_MAST3R_CHECKPOINT``, e.g.
``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth``). The clone is put on ``sys.path`` when the matcher is
constructed, never at import.

What it does, per pair: resize each image so its long side is ``image_size`` (512, the training size) and
centre-crop both sides to multiples of 16 (as dust3r's ``load_images`` does, but with the transform recorded so
that pixels map back exactly); run the network on (image0, image1); match the two dense descriptor maps with
``mast3r.fast_nn.fast_reciprocal_NNs`` (reciprocal nearest neighbours seeded on a ``subsample``-pixel grid);
drop matches within 3 px of the crop border; return them in original pixels with ``points3D``, image 0's pointmap at
the matched pixels, in camera-0 coordinates (the model's scale: metric-ish for the ``metric`` checkpoint).

Safety: MASt3R's own loader unpickles the whole checkpoint and ``eval``-s the architecture string stored in it. This
adapter loads with ``torch.load(weights_only=True)`` (allow-listing only ``argparse.Namespace``, where the string
lives) and parses that string with :func:`parse_model_spec`, which accepts literals only.

This adapter cannot be run in peng-geo's CI (no checkout, no weights, and no torchvision beside torch 2.13 there);
only the unavailable path, the config validation and the architecture-string parser are tested.
"""
from __future__ import annotations

import ast
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from matchers._weights import missing_modules
from matchers.base import (ImageLike, Matcher, MatcherConfig, Matches, Resize, apply_resize, check_path,
                           check_positive_int, load_image)
from matchers.errors import MatcherError, MatcherUnavailable
from matchers.registry import register

REPO_ENV = "PENG_GEO_MAST3R_REPO"
CHECKPOINT_ENV = "PENG_GEO_MAST3R_CHECKPOINT"
# The clone's own requirements (mast3r/requirements.txt + dust3r/requirements.txt) that its inference path imports.
_REQUIRED_MODULES = ("torch", "torchvision", "roma", "einops", "huggingface_hub", "scipy")
_BORDER_PX = 3


def _setting(options: dict[str, Any], key: str, env: str) -> tuple[str | None, str]:
    """The value of a path setting and where it came from (for messages)."""
    if options.get(key) is not None:
        return str(options[key]), f"config {key}"
    if os.environ.get(env):
        return os.environ[env], f"env var {env}"
    return None, ""


def _repo_reason(config: dict[str, Any]) -> str | None:
    value, source = _setting(config, "repo_path", REPO_ENV)
    if value is None:
        return (f"no MASt3R checkout: git clone --recursive https://github.com/naver/mast3r /some/dir, then set "
                f"{REPO_ENV}=/some/dir or pass repo_path='/some/dir'")
    repo = Path(value).expanduser()
    if not (repo / "mast3r" / "model.py").is_file():
        return f"{source}={value!r} is not a MASt3R checkout (no mast3r/model.py in it)"
    if not (repo / "dust3r" / "dust3r").is_dir():
        return (f"{source}={value!r} lacks the dust3r submodule (no dust3r/dust3r): run "
                "'git submodule update --init --recursive' in it")
    return None


def _checkpoint_reason(config: dict[str, Any]) -> str | None:
    value, source = _setting(config, "checkpoint", CHECKPOINT_ENV)
    if value is None:
        return (f"no MASt3R checkpoint: download MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth "
                f"(https://download.europe.naverlabs.com/ComputerVision/MASt3R/) and set {CHECKPOINT_ENV}=/path/to/it "
                "or pass checkpoint='/path/to/it'")
    if not Path(value).expanduser().is_file():
        return f"{source}={value!r} is not a file"
    return None


# --- the architecture string -------------------------------------------------------------------------------------------

_ALLOWED_NAMES = {"inf": float("inf"), "True": True, "False": False, "None": None}


def _literal(node: ast.AST) -> Any:
    """Evaluate a literal node: numbers, strings, tuples/lists, ``-x``, ``inf``. Anything else is refused."""
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, (ast.Tuple, ast.List)):
        values = [_literal(element) for element in node.elts]
        return tuple(values) if isinstance(node, ast.Tuple) else values
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        value = _literal(node.operand)
        if not isinstance(value, (int, float)):
            raise MatcherError("MASt3R model spec: unary sign on a non-number")
        return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, ast.Name) and node.id in _ALLOWED_NAMES:
        return _ALLOWED_NAMES[node.id]
    raise MatcherError(f"MASt3R model spec: only literals are allowed, found {ast.dump(node)[:80]}")


def parse_model_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """Parse ``"AsymmetricMASt3R(pos_embed='RoPE100', depth_mode=('exp', -inf, inf), ...)"`` safely.

    Returns ``(class_name, kwargs)``. Positional arguments, attribute access, calls inside arguments and every
    non-literal are refused, so a crafted checkpoint cannot run code through this string.
    """
    try:
        tree = ast.parse(spec.strip(), mode="eval")
    except SyntaxError as exc:
        raise MatcherError(f"MASt3R model spec is not a call expression: {spec[:80]!r}") from exc
    call = tree.body
    if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name) or call.args:
        raise MatcherError(f"MASt3R model spec must be ClassName(key=value, ...), got {spec[:80]!r}")
    kwargs = {}
    for keyword in call.keywords:
        if keyword.arg is None:
            raise MatcherError("MASt3R model spec: **kwargs are not allowed")
        kwargs[keyword.arg] = _literal(keyword.value)
    return call.func.id, kwargs


def _inference_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    """What MASt3R's own loader changes for inference: any aspect ratio, no landscape-only transposition."""
    out = dict(kwargs)
    if out.get("patch_embed_cls") == "ManyAR_PatchEmbed":
        out["patch_embed_cls"] = "PatchEmbedDust3R"
    out["landscape_only"] = False
    return out


# --- preprocessing with a recorded transform ----------------------------------------------------------------------------

def plan_network_input(width: int, height: int, long_side: int) -> tuple[Resize, tuple[int, int, int, int]]:
    """Resize so the long side is ``long_side`` (up or down, as dust3r does), then a centred crop to multiples of 16.

    Returns the Resize plan and the crop ``(left, top, crop_width, crop_height)`` in resized pixels. A network pixel
    ``(u, v)`` maps to the resized image at ``(u + left, v + top)`` and then through ``plan.to_original``.
    """
    scale = long_side / max(width, height)
    plan = Resize((width, height), (max(16, round(width * scale)), max(16, round(height * scale))))
    new_w, new_h = plan.new_size
    crop_w, crop_h = (new_w // 16) * 16, (new_h // 16) * 16
    left, top = (new_w - crop_w) // 2, (new_h - crop_h) // 2
    return plan, (left, top, crop_w, crop_h)


@dataclass(frozen=True)
class MASt3RConfig(MatcherConfig):
    """``resize_max`` must stay None (MASt3R's input size is ``image_size``; kept for a uniform API); ``repo_path``:
    the clone, else PENG_GEO_MAST3R_REPO; ``checkpoint``: the .pth, else PENG_GEO_MAST3R_CHECKPOINT; ``image_size``:
    the long side fed to the network (512 for the released checkpoint); ``subsample``: grid step of the
    reciprocal-NN seeds, in network pixels; ``device``: None for cuda if available, else cpu."""

    repo_path: str | None = None
    checkpoint: str | None = None
    image_size: int = 512
    subsample: int = 8
    max_matches: int | None = None
    device: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.resize_max is not None:  # silently ignoring it would run at another size than asked for
            raise MatcherError(f"mast3r has no resize_max (got {self.resize_max!r}): set image_size, the long "
                               "side fed to the network (a multiple of 16, 512 for the released checkpoint)")
        check_path(self, "repo_path")
        check_path(self, "checkpoint")
        for key, low in (("image_size", 64), ("subsample", 1)):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise MatcherError(f"{key} must be an integer >= {low}, got {value!r}")
        if self.image_size % 16:
            raise MatcherError(f"image_size must be a multiple of 16 (the ViT patch size), got {self.image_size}")
        check_positive_int(self, "max_matches", allow_none=True)


@register("mast3r")
class MASt3RMatcher(Matcher):
    """Dense matches + image 0's 3D points from a user's MASt3R checkout (see the module docstring)."""

    Config = MASt3RConfig

    @classmethod
    def availability(cls, **options: Any) -> bool | str:
        reasons = [r for r in (_repo_reason(options), _checkpoint_reason(options)) if r]
        missing = missing_modules(*_REQUIRED_MODULES)
        if missing:
            reasons.append(f"missing Python package(s) {missing} needed by MASt3R "
                           "(pip install -r <repo>/requirements.txt -r <repo>/dust3r/requirements.txt)")
        return "; ".join(reasons) if reasons else True

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        settings = self.config.to_dict()       # the validated options, with their defaults
        reason = self.availability(**settings)
        if reason is not True:
            raise MatcherUnavailable(f"matcher 'mast3r' is unavailable: {reason}")
        import torch

        self._torch = torch
        self._device = torch.device(self.config.device or ("cuda" if torch.cuda.is_available() else "cpu"))
        repo = Path(_setting(settings, "repo_path", REPO_ENV)[0]).expanduser().resolve()  # type: ignore[arg-type]
        for path in (repo, repo / "dust3r"):  # mast3r imports dust3r as a top-level package
            if str(path) not in sys.path:
                sys.path.insert(0, str(path))
        self._model = self._load_model(Path(_setting(settings, "checkpoint", CHECKPOINT_ENV)[0]).expanduser())
        from mast3r.fast_nn import fast_reciprocal_NNs

        self._reciprocal_nns = fast_reciprocal_NNs

    def _load_model(self, checkpoint: Path) -> Any:
        import argparse

        torch = self._torch
        try:
            with torch.serialization.safe_globals([argparse.Namespace]):
                ckpt = torch.load(str(checkpoint), map_location="cpu", weights_only=True)
        except Exception as exc:
            raise MatcherUnavailable(f"cannot read MASt3R checkpoint {checkpoint} with weights_only=True: "
                                     f"{type(exc).__name__}: {exc}") from exc
        try:
            spec, state_dict = ckpt["args"].model, ckpt["model"]
        except (KeyError, AttributeError, TypeError) as exc:
            raise MatcherUnavailable(f"{checkpoint} is not a MASt3R training checkpoint (needs 'args.model' and "
                                     "'model')") from exc
        class_name, kwargs = parse_model_spec(spec)
        if class_name != "AsymmetricMASt3R":
            raise MatcherUnavailable(f"{checkpoint} holds a {class_name}, not an AsymmetricMASt3R")
        from mast3r.model import AsymmetricMASt3R

        model = AsymmetricMASt3R(**_inference_kwargs(kwargs))
        result = model.load_state_dict(state_dict, strict=False)
        if result.missing_keys:
            raise MatcherUnavailable(f"{checkpoint} does not fit the architecture it names: missing "
                                     f"{result.missing_keys[:4]}")
        return model.to(self._device).eval()

    def _view(self, image: ImageLike, index: int) -> tuple[dict[str, Any], Resize, tuple[int, int, int, int]]:
        """One dust3r view dict (img in [-1, 1], true_shape) plus the transform back to original pixels."""
        torch = self._torch
        rgb = load_image(image)
        height, width = rgb.shape[:2]
        plan, (left, top, crop_w, crop_h) = plan_network_input(width, height, self.config.image_size)
        resized = apply_resize(rgb, plan)[top:top + crop_h, left:left + crop_w]
        tensor = torch.from_numpy(np.ascontiguousarray(resized)).permute(2, 0, 1)[None].float()
        tensor = (tensor / 255.0 - 0.5) / 0.5  # dust3r's ImgNorm
        view = {"img": tensor.to(self._device), "true_shape": torch.tensor([[crop_h, crop_w]], dtype=torch.int32),
                "idx": index, "instance": str(index)}
        return view, plan, (left, top, crop_w, crop_h)

    def match(self, image0: ImageLike, image1: ImageLike) -> Matches:
        torch = self._torch
        start = time.perf_counter()
        view0, plan0, crop0 = self._view(image0, 0)
        view1, plan1, crop1 = self._view(image1, 1)
        with torch.no_grad():
            pred0, pred1 = self._model(view0, view1)
        inferred = time.perf_counter()
        desc0, desc1 = pred0["desc"][0], pred1["desc"][0]  # (H, W, D), image 0 / image 1
        xy0, xy1 = self._reciprocal_nns(desc0, desc1, subsample_or_initxy1=self.config.subsample,
                                        device=self._device, dist="dot", block_size=2 ** 13)
        xy0, xy1 = np.asarray(xy0, dtype=np.int64), np.asarray(xy1, dtype=np.int64)
        keep = self._inside(xy0, crop0) & self._inside(xy1, crop1)
        xy0, xy1 = xy0[keep], xy1[keep]
        conf0 = pred0["desc_conf"][0].cpu().numpy()[xy0[:, 1], xy0[:, 0]]
        conf1 = pred1["desc_conf"][0].cpu().numpy()[xy1[:, 1], xy1[:, 0]]
        scores = 1.0 - 1.0 / np.maximum(np.minimum(conf0, conf1), 1.0)  # conf is exp-mapped to [1, inf)
        points3d = pred0["pts3d"][0].cpu().numpy()[xy0[:, 1], xy0[:, 0]].astype(np.float64)
        order = np.argsort(-scores, kind="stable")[: self.config.max_matches]
        keypoints0 = plan0.to_original(xy0[order] + np.array(crop0[:2]))
        keypoints1 = plan1.to_original(xy1[order] + np.array(crop1[:2]))
        end = time.perf_counter()
        finite = np.isfinite(points3d[order]).all(axis=1)
        return Matches(keypoints0[finite], keypoints1[finite], scores[order][finite],
                       {"inference_s": inferred - start, "match_s": end - inferred, "total_s": end - start},
                       points3D=points3d[order][finite])

    @staticmethod
    def _inside(xy: np.ndarray, crop: tuple[int, int, int, int]) -> np.ndarray:
        _, _, width, height = crop
        return ((xy[:, 0] >= _BORDER_PX) & (xy[:, 0] < width - _BORDER_PX)
                & (xy[:, 1] >= _BORDER_PX) & (xy[:, 1] < height - _BORDER_PX))


__all__ = ["MASt3RMatcher", "parse_model_spec", "plan_network_input", "REPO_ENV", "CHECKPOINT_ENV"]
