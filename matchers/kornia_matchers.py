"""Learned matchers from kornia: ``loftr`` (detector-free, dense) and ``disk_lightglue`` (DISK features + LightGlue).

Weights never come from the network. Each model is built with random initialisation (kornia's ``pretrained=None`` /
``features=None`` / ``DISK()``) and then loaded with ``torch.load(path, map_location="cpu", weights_only=True)`` from,
in this order, the config key, the environment variable, or the torch hub cache under the file name kornia 0.9.2 would
have downloaded (see :data:`LOFTR_WEIGHTS`, :data:`DISK_WEIGHTS`, :data:`LIGHTGLUE_DISK_WEIGHTS`). Without weights,
:meth:`availability` returns the reason and :func:`matchers.get_matcher` raises :class:`MatcherUnavailable` with it.

torch and kornia are imported only when a matcher is constructed, so registering these names costs nothing.

Pixel conventions: kornia's LoFTR returns positions in the frame of the reference implementation, where pixel
``(x, y)``'s centre is at ``(x + 0.5, y + 0.5)``: 0.5 is subtracted to reach OpenCV's frame. DISK returns integer
pixel centres, already OpenCV's frame.

Measured on this machine (2 cores, CPU, random weights): LoFTR 313x471 + 240x320 ~3 s; DISK 313x471 ~1.5-3 s per
image; LightGlue 1024 x 1024 keypoints ~6 s without early stopping (trained weights stop earlier).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from matchers._weights import WeightsSpec, find_weights, missing_modules
from matchers.base import (FeatureMatcher, Features, ImageLike, Matcher, MatcherConfig, Matches, apply_resize,
                           check_path, check_positive_int, load_image, plan_resize, rgb_to_grey, set_option)
from matchers.errors import MatcherError, MatcherUnavailable
from matchers.registry import register

_HF = "https://huggingface.co/kornia"

# Cache file names mirror kornia 0.9.2 (kornia.feature.loftr.loftr.urls, kornia.feature.disk.disk.urls, and the file
# name LightGlue.__init__ builds); tests/test_matchers_kornia.py checks they still agree with the installed kornia.
LOFTR_WEIGHTS: dict[str, WeightsSpec] = {
    name: WeightsSpec(f"LoFTR {name} weights", "weights", "PENG_GEO_LOFTR_WEIGHTS", file, f"{_HF}/loftr/resolve/main/{file}")
    for name, file in (("outdoor", "loftr_outdoor.ckpt"), ("indoor", "loftr_indoor.ckpt"),
                       ("indoor_new", "loftr_indoor_ds_new.ckpt"))
}
DISK_WEIGHTS: dict[str, WeightsSpec] = {
    name: WeightsSpec(f"DISK {name} weights", "disk_weights", "PENG_GEO_DISK_WEIGHTS", file,
                      f"{_HF}/disk/resolve/main/{file}")
    for name, file in (("depth", "depth-save.pth"), ("epipolar", "epipolar-save.pth"))
}
LIGHTGLUE_DISK_WEIGHTS = WeightsSpec(
    "LightGlue weights for DISK", "lightglue_weights", "PENG_GEO_LIGHTGLUE_WEIGHTS", "disk_lightglue_v0-1_arxiv.pth",
    "https://github.com/cvg/LightGlue/releases/download/v0.1_arxiv/disk_lightglue.pth")

_REQUIRED = ("torch", "kornia")


# --- shared helpers ----------------------------------------------------------------------------------------------------

def _missing_packages_reason() -> str | None:
    missing = missing_modules(*_REQUIRED)
    if missing:
        return f"missing Python package(s) {missing}: pip install torch==2.13.0 kornia==0.9.2"
    return None


def _check_choice(config: MatcherConfig, key: str, choices: Any) -> None:
    if getattr(config, key) not in choices:
        raise MatcherError(f"{key} must be one of {sorted(choices)}, got {getattr(config, key)!r}")


def _check_float(config: MatcherConfig, key: str, low: float, high: float) -> None:
    value = getattr(config, key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
        raise MatcherError(f"{key} must be a number in [{low}, {high}], got {value!r}")
    set_option(config, key, float(value))


def _resolve_device(device: str | None) -> Any:
    import torch

    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise MatcherError(f"device must be None, 'cpu', 'cuda' or 'cuda:N', got {device!r}") from exc


def _weights_or_raise(spec: WeightsSpec, config_value: Any) -> Path:
    found = find_weights(spec, config_value)
    if isinstance(found, str):
        raise MatcherUnavailable(found)
    return found


def load_state_dict_file(path: Path, nested_keys: tuple[str, ...] = ("state_dict", "model")) -> dict[str, Any]:
    """Read a checkpoint safely (``weights_only=True``) and return its tensor dict.

    Accepts a bare state dict or one nested under any of ``nested_keys`` (Lightning's ``state_dict``, DISK's
    ``extractor``), and strips a ``matcher.`` prefix (the original LoFTR / xfeat checkpoints carry it).
    """
    import torch

    try:
        checkpoint = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt file, pickled custom classes: say which file and why
        raise MatcherUnavailable(f"cannot read weights file {path} with torch.load(weights_only=True): "
                                 f"{type(exc).__name__}: {exc}") from exc
    for key in nested_keys:
        if isinstance(checkpoint, dict) and isinstance(checkpoint.get(key), dict):
            checkpoint = checkpoint[key]
            break
    if not isinstance(checkpoint, dict) or not all(isinstance(v, torch.Tensor) for v in checkpoint.values()):
        raise MatcherUnavailable(f"weights file {path} holds no state dict of tensors (looked at the top level and "
                                 f"under {list(nested_keys)})")
    prefix = "matcher."
    return {k[len(prefix):] if k.startswith(prefix) else k: v for k, v in checkpoint.items()}


def load_into(model: Any, state_dict: dict[str, Any], path: Path, what: str,
              optional_buffers: tuple[str, ...] = ()) -> None:
    """``model.load_state_dict`` that fails with a clear message when the file is for a different network."""
    result = model.load_state_dict(state_dict, strict=False)
    missing = [k for k in result.missing_keys if k not in optional_buffers]
    if missing or result.unexpected_keys:
        raise MatcherUnavailable(f"weights file {path} does not fit {what}: {len(missing)} missing keys "
                                 f"{missing[:4]}, {len(result.unexpected_keys)} unexpected keys "
                                 f"{result.unexpected_keys[:4]}")
    model.eval()


def _rgb_tensor(image: np.ndarray, device: Any) -> Any:
    """(H, W, 3) uint8 -> (1, 3, H, W) float32 in [0, 1]."""
    import torch

    return torch.from_numpy(image).permute(2, 0, 1)[None].float().div_(255.0).to(device)


# --- LoFTR -------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LoFTRConfig(MatcherConfig):
    """``resize_max`` 640 (LoFTR's training size); ``pretrained``: "outdoor" (MegaDepth), "indoor", "indoor_new"
    (ScanNet); ``weights``: the checkpoint, else PENG_GEO_LOFTR_WEIGHTS, else the torch hub cache;
    ``match_threshold``: the coarse dual-softmax confidence threshold (kornia's default); ``max_matches``: keep the N
    most confident, or all; ``device``: None for cuda if available, else cpu."""

    resize_max: int | None = 640
    pretrained: str = "outdoor"
    weights: str | None = None
    match_threshold: float = 0.2
    max_matches: int | None = None
    device: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_choice(self, "pretrained", LOFTR_WEIGHTS)
        check_path(self, "weights")
        _check_float(self, "match_threshold", 0.0, 1.0)
        check_positive_int(self, "max_matches", allow_none=True)


@dataclass(frozen=True)
class DiskLightGlueConfig(MatcherConfig):
    """``disk_checkpoint``: "depth" (more precise) or "epipolar" (covers more of the image); ``disk_weights`` /
    ``lightglue_weights``: checkpoints, else PENG_GEO_DISK_WEIGHTS / PENG_GEO_LIGHTGLUE_WEIGHTS, else the torch hub
    cache; ``match_threshold``: LightGlue's filter_threshold; ``depth_confidence`` (early stopping) and
    ``width_confidence`` (point pruning): -1 disables."""

    resize_max: int | None = 1024
    max_keypoints: int | None = 2048
    disk_checkpoint: str = "depth"
    disk_weights: str | None = None
    lightglue_weights: str | None = None
    match_threshold: float = 0.1
    depth_confidence: float = 0.95
    width_confidence: float = 0.99
    device: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_choice(self, "disk_checkpoint", DISK_WEIGHTS)
        check_path(self, "disk_weights")
        check_path(self, "lightglue_weights")
        check_positive_int(self, "max_keypoints", allow_none=True)
        _check_float(self, "match_threshold", 0.0, 1.0)
        for key in ("depth_confidence", "width_confidence"):
            if getattr(self, key) != -1:
                _check_float(self, key, 0.0, 1.0)


@register("loftr")
class LoFTRMatcher(Matcher):
    """kornia LoFTR: dense transformer matching of two grey images, no detector.

    Images are resized so the longest side is at most ``resize_max`` (640: LoFTR's training size, and CPU time grows
    with the square of it) and each side is rounded to a multiple of 8, LoFTR's coarse stride; coordinates are
    mapped back exactly (per-axis scales).
    """

    Config = LoFTRConfig

    @classmethod
    def availability(cls, **options: Any) -> bool | str:
        reason = _missing_packages_reason()
        if reason:
            return reason
        pretrained = options.get("pretrained", cls.Config.pretrained)
        if pretrained not in LOFTR_WEIGHTS:
            raise MatcherError(f"pretrained must be one of {sorted(LOFTR_WEIGHTS)}, got {pretrained!r}")
        found = find_weights(LOFTR_WEIGHTS[pretrained], options.get("weights"))
        return found if isinstance(found, str) else True

    def __init__(self, **config: Any) -> None:
        super().__init__(**config)
        self._device = _resolve_device(self.config.device)
        self._model = self._build()

    def _build(self) -> Any:
        import copy

        from kornia.feature.loftr.loftr import LoFTR, default_cfg

        spec = LOFTR_WEIGHTS[self.config.pretrained]
        path = _weights_or_raise(spec, self.config.weights)
        model_config = copy.deepcopy(default_cfg)
        model_config["match_coarse"]["thr"] = self.config.match_threshold
        if self.config.pretrained == "indoor_new":
            model_config["coarse"]["temp_bug_fix"] = True  # that checkpoint was trained with the fixed encoding
        model = LoFTR(pretrained=None, config=model_config)
        load_into(model, load_state_dict_file(path), path, f"LoFTR ({self.config.pretrained})")
        return model.to(self._device)

    def _prepare(self, image: ImageLike) -> tuple[Any, Any]:
        """Image -> ((1, 1, H', W') float tensor in [0, 1], the Resize plan)."""
        import torch

        grey = rgb_to_grey(load_image(image))
        height, width = grey.shape
        plan = plan_resize(width, height, self.config.resize_max, multiple=8)
        resized = apply_resize(grey, plan)
        return torch.from_numpy(resized)[None, None].float().div_(255.0).to(self._device), plan

    def match(self, image0: ImageLike, image1: ImageLike) -> Matches:
        import torch

        start = time.perf_counter()
        tensor0, plan0 = self._prepare(image0)
        tensor1, plan1 = self._prepare(image1)
        prepared = time.perf_counter()
        with torch.inference_mode():
            out = self._model({"image0": tensor0, "image1": tensor1})
        keypoints0 = out["keypoints0"].double().cpu().numpy() - 0.5  # reference frame -> OpenCV frame
        keypoints1 = out["keypoints1"].double().cpu().numpy() - 0.5
        scores = out["confidence"].double().cpu().numpy()
        order = np.argsort(-scores, kind="stable")[: self.config.max_matches]
        end = time.perf_counter()
        return Matches(plan0.to_original(keypoints0[order]), plan1.to_original(keypoints1[order]), scores[order],
                       {"preprocess_s": prepared - start, "match_s": end - prepared, "total_s": end - start})


# --- DISK + LightGlue --------------------------------------------------------------------------------------------------

@register("disk_lightglue")
class DISKLightGlueMatcher(FeatureMatcher):
    """kornia DISK keypoints + descriptors (128-D), matched by LightGlue trained for DISK.

    Features are separable (``extract`` once per image, cache them in a FeatureStore). LightGlue normalises keypoints
    by the image size, so features in the original frame match exactly as they would in the resized one.
    """

    Config = DiskLightGlueConfig

    @classmethod
    def availability(cls, **options: Any) -> bool | str:
        reason = _missing_packages_reason()
        if reason:
            return reason
        checkpoint = options.get("disk_checkpoint", cls.Config.disk_checkpoint)
        if checkpoint not in DISK_WEIGHTS:
            raise MatcherError(f"disk_checkpoint must be one of {sorted(DISK_WEIGHTS)}, got {checkpoint!r}")
        reasons = [found for found in (find_weights(DISK_WEIGHTS[checkpoint], options.get("disk_weights")),
                                       find_weights(LIGHTGLUE_DISK_WEIGHTS, options.get("lightglue_weights")))
                   if isinstance(found, str)]
        return "; ".join(reasons) if reasons else True

    def __init__(self, **config: Any) -> None:
        super().__init__(**config)
        self._device = _resolve_device(self.config.device)
        self._disk = self._build_disk()
        self._lightglue = self._build_lightglue()

    def _build_disk(self) -> Any:
        from kornia.feature import DISK

        path = _weights_or_raise(DISK_WEIGHTS[self.config.disk_checkpoint], self.config.disk_weights)
        model = DISK()
        load_into(model, load_state_dict_file(path, ("extractor", "state_dict", "model")), path, "DISK")
        return model.to(self._device)

    def _build_lightglue(self) -> Any:
        from kornia.feature import LightGlue

        path = _weights_or_raise(LIGHTGLUE_DISK_WEIGHTS, self.config.lightglue_weights)
        # features=None builds the architecture without downloading; input_dim=128 is the "disk" preset.
        model = LightGlue(features=None, input_dim=128, filter_threshold=self.config.match_threshold,
                          depth_confidence=self.config.depth_confidence,
                          width_confidence=self.config.width_confidence)
        state_dict = _rename_lightglue_keys(load_state_dict_file(path), model.conf.n_layers)
        # confidence_thresholds is derived from the config, not learned; released checkpoints may lack it.
        load_into(model, state_dict, path, "LightGlue (DISK)", optional_buffers=("confidence_thresholds",))
        return model.to(self._device)

    def _detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        import torch

        if max(image.shape[:2]) <= 16:
            # DISK's U-Net pads to multiples of 16 and instance-normalises its 1/16 bottleneck, which raises on a
            # single cell: an image this small has no features.
            return np.empty((0, 2)), np.empty((0, 128), np.float32), np.empty(0)
        with torch.inference_mode():
            features = self._disk(_rgb_tensor(image, self._device), n=self.config.max_keypoints,
                                  window_size=5, score_threshold=0.0, pad_if_not_divisible=True)[0]
        return (features.keypoints.double().cpu().numpy(), features.descriptors.float().cpu().numpy(),
                features.detection_scores.double().cpu().numpy())

    def _match_descriptors(self, features0: Features, features1: Features) -> tuple[np.ndarray, np.ndarray]:
        import torch

        def side(features: Features) -> dict[str, Any]:
            return {"keypoints": torch.from_numpy(features.keypoints).float()[None].to(self._device),
                    "descriptors": torch.from_numpy(np.asarray(features.descriptors, np.float32))[None]
                    .to(self._device),
                    "image_size": torch.tensor([features.image_size], dtype=torch.float32, device=self._device)}

        if features0.descriptors.shape[1] != 128 or features1.descriptors.shape[1] != 128:
            raise MatcherError("disk_lightglue needs 128-D DISK descriptors, got "
                               f"{features0.descriptors.shape[1]} and {features1.descriptors.shape[1]}")
        with torch.inference_mode():
            out = self._lightglue({"image0": side(features0), "image1": side(features1)})
        pairs = out["matches"][0].cpu().numpy().astype(np.int64).reshape(-1, 2)
        scores = out["scores"][0].double().cpu().numpy()
        return pairs, scores


def _rename_lightglue_keys(state_dict: dict[str, Any], n_layers: int) -> dict[str, Any]:
    """Map the layer names of the released cvg/LightGlue checkpoints (``self_attn.{i}``, ``cross_attn.{i}``) to the
    module layout (``transformers.{i}.self_attn``) that kornia's LightGlue uses; new-style keys pass unchanged."""
    renamed = {}
    for key, value in state_dict.items():
        for i in range(n_layers):
            for kind in ("self_attn", "cross_attn"):
                old = f"{kind}.{i}."
                if key.startswith(old):
                    key = f"transformers.{i}.{kind}." + key[len(old):]
        renamed[key] = value
    return renamed


__all__ = ["LoFTRMatcher", "DISKLightGlueMatcher", "LOFTR_WEIGHTS", "DISK_WEIGHTS", "LIGHTGLUE_DISK_WEIGHTS",
           "load_state_dict_file"]
