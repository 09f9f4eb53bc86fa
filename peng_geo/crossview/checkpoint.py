"""Cross-view checkpoints: safetensors (preferred) or torch files read with ``weights_only=True`` -- never pickle.

A peng-geo cross-view checkpoint is a safetensors file with keys ``street.<timm key>``, ``satellite.<timm key>`` and
``logit_scale``, and the :class:`~peng_geo.crossview.model.ModelSpec` as JSON in its metadata (key
``peng_geo_crossview``). A torch file (``.pt``/``.pth``/``.bin``) with the same keys (optionally under
``"state_dict"`` or ``"model"``) also loads; its architecture is inferred from the tensor shapes.

A single-encoder checkpoint (timm's ImageNet ``convnext_tiny``, or Sample4Geo's shared ``model.*`` backbone) is turned
into a two-encoder one with :func:`convert_backbone` (both encoders start from the same weights), or loaded into a
model with :func:`load_backbone`. Keys are matched by name; missing, unexpected and wrongly shaped keys are reported
(:class:`LoadReport`), and a strict load refuses any of them with a message naming the file.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from peng_geo.crossview.model import ARCHS, CrossViewModel, ModelSpec
from peng_geo.errors import CrossViewError
from peng_geo.fileio import atomic_write_bytes

META_KEY = "peng_geo_crossview"
FORMAT = "peng-geo/crossview-weights/1"
TORCH_SUFFIXES = {".pt", ".pth", ".bin", ".ckpt"}
# Keys of a timm classifier that a retrieval encoder does not have (ImageNet's 1000-way head.fc), ignored with a note.
_CLASSIFIER = re.compile(r"^head\.fc\.")


@dataclass
class LoadReport:
    """What a load found: keys the model needs but the file lacks, keys the file has but the model does not, keys
    of the wrong shape ``(key, file shape, model shape)``, and classifier keys ignored on purpose."""

    file: str
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple, tuple]] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    loaded: int = 0

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def summary(self) -> str:
        def few(keys: list) -> str:
            return ", ".join(map(str, keys[:4])) + (", ..." if len(keys) > 4 else "")
        parts = [f"{self.loaded} tensors loaded"]
        if self.missing:
            parts.append(f"{len(self.missing)} missing keys ({few(self.missing)})")
        if self.unexpected:
            parts.append(f"{len(self.unexpected)} unexpected keys ({few(self.unexpected)})")
        if self.mismatched:
            parts.append(f"{len(self.mismatched)} keys of the wrong shape ("
                         + few([f"{k}: file {tuple(a)} vs model {tuple(b)}" for k, a, b in self.mismatched]) + ")")
        if self.ignored:
            parts.append(f"{len(self.ignored)} classifier keys ignored ({few(self.ignored)})")
        return "; ".join(parts)


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------- reading files
def read_state(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors, metadata) of a safetensors or torch file; CrossViewError naming the file when it is missing,
    unreadable, corrupt, or not a flat mapping of names to tensors."""
    path = Path(path)
    if path.is_dir():
        raise CrossViewError(f"weights {path} is a folder; expected a .safetensors (or .pt/.pth) checkpoint file")
    if not path.is_file():
        raise CrossViewError(f"weights file {path} not found; expected a .safetensors (or .pt/.pth) cross-view "
                             "checkpoint (train one with `peng-geo train-crossview`)")
    if path.suffix.lower() in TORCH_SUFFIXES:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # corrupt zip, pickled objects refused by weights_only, truncated file
            raise CrossViewError(f"weights file {path} could not be read as a torch checkpoint with "
                                 f"weights_only=True ({type(exc).__name__}: {_first_line(exc)}); expected a state "
                                 "dict of tensors (convert it to .safetensors)") from None
        for key in ("state_dict", "model", "model_state_dict"):
            if isinstance(obj, dict) and isinstance(obj.get(key), dict):
                obj = obj[key]
                break
        if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
            raise CrossViewError(f"weights file {path} holds a {type(obj).__name__}, not a mapping of names to "
                                 "tensors; expected a state dict")
        return {str(k): v for k, v in obj.items()}, {}
    try:
        from safetensors import safe_open
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            meta = dict(fh.metadata() or {})
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as exc:  # safetensors' SafetensorError: bad header, truncated data
        raise CrossViewError(f"weights file {path} is not a valid safetensors file ({type(exc).__name__}: "
                             f"{_first_line(exc)}); expected a cross-view checkpoint written by "
                             "`peng-geo train-crossview` or peng_geo.crossview.convert_backbone") from None
    return tensors, meta


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:200] if text else ""


def infer_spec(state: dict[str, torch.Tensor], prefix: str = "street.") -> ModelSpec:
    """The architecture of a state dict from its shapes (stem width, blocks per stage, head projection)."""
    stem = state.get(f"{prefix}stem.0.weight")
    if stem is None:
        raise CrossViewError(f"no key {prefix}stem.0.weight: not a ConvNeXt encoder with timm names")
    depths = []
    for i in range(4):
        pattern = re.compile(rf"{re.escape(prefix)}stages\.{i}\.blocks\.(\d+)\.")
        blocks = {int(m.group(1)) for m in map(pattern.match, state) if m}
        depths.append(max(blocks) + 1 if blocks else 0)
    width = int(stem.shape[0])
    for name, (d, w) in ARCHS.items():
        if tuple(depths) == d and width == w[0]:
            fc = state.get(f"{prefix}head.fc.weight")
            embed = int(fc.shape[0]) if fc is not None and fc.shape[0] != 1000 else w[-1]
            return ModelSpec(arch=name, embed_dim=embed)
    raise CrossViewError(f"a ConvNeXt with depths {depths} and stem width {width} is none of the known "
                         f"architectures {sorted(ARCHS)}")


# ---------------------------------------------------------------------------------------------- loading into models
def load_into(module: torch.nn.Module, state: dict[str, torch.Tensor], file: str, *, strict: bool = True,
              ignore_classifier: bool = False) -> LoadReport:
    """Copy ``state`` into ``module`` by key; report (and when ``strict``, refuse) missing, unexpected and wrongly
    shaped keys. ``ignore_classifier``: a timm ImageNet head (``head.fc.*``) the module lacks is skipped."""
    own = module.state_dict()
    report = LoadReport(file=file)
    take = {}
    for k, v in state.items():
        if k not in own:
            base = k.split(".", 1)[1] if k.startswith(("street.", "satellite.")) else k
            (report.ignored if ignore_classifier and _CLASSIFIER.search(base) else report.unexpected).append(k)
        elif tuple(v.shape) != tuple(own[k].shape):
            report.mismatched.append((k, tuple(v.shape), tuple(own[k].shape)))
        else:
            take[k] = v
    report.missing = [k for k in own if k not in state]
    if strict and not report.ok:
        raise CrossViewError(f"weights file {file} does not match the model: {report.summary()}")
    with torch.no_grad():
        for k, v in take.items():
            own[k].copy_(v.to(own[k].dtype))
    report.loaded = len(take)
    return report


def load_model(path: str | Path, spec: ModelSpec | None = None, *, device: str | torch.device = "cpu",
               strict: bool = True) -> tuple[CrossViewModel, LoadReport]:
    """A :class:`CrossViewModel` from a checkpoint file, in eval mode on ``device``.

    The spec comes from the file's metadata (safetensors written by peng-geo), else from ``spec``, else is inferred
    from the tensor shapes. A ``spec`` that contradicts the file's metadata is an error naming both."""
    path = Path(path)
    state, meta = read_state(path)
    file_spec = None
    if META_KEY in meta:
        try:
            info = json.loads(meta[META_KEY])
            file_spec = ModelSpec.from_dict(info["spec"])
        except (ValueError, KeyError, TypeError, CrossViewError) as exc:   # ValueError: json's; ours: ModelSpec's
            raise CrossViewError(f"weights file {path}: unreadable {META_KEY!r} metadata ({exc})") from None
    if file_spec is not None and spec is not None and (file_spec.arch, file_spec.embed_dim) != (spec.arch,
                                                                                                 spec.embed_dim):
        raise CrossViewError(f"weights file {path} holds a {file_spec.arch} model with {file_spec.embed_dim}-d "
                             f"embeddings, but a {spec.arch} with {spec.embed_dim}-d embeddings was expected")
    if file_spec is None and spec is None:
        if not any(k.startswith("street.") for k in state):
            raise CrossViewError(f"weights file {path} has no 'street.*' keys: expected a two-encoder cross-view "
                                 "checkpoint (keys street.*, satellite.*, logit_scale); a single timm/Sample4Geo "
                                 "backbone must first go through peng_geo.crossview.convert_backbone")
        try:
            spec = infer_spec(state)
        except CrossViewError as exc:
            raise CrossViewError(f"weights file {path}: {exc}") from None
    model = CrossViewModel(file_spec or spec)
    report = load_into(model, state, str(path), strict=strict)
    return model.to(device).eval(), report


def save_model(model: CrossViewModel, path: str | Path, info: dict[str, Any] | None = None) -> Path:
    """Write the model as safetensors (atomically) with its spec (and ``info``, e.g. training figures) as metadata."""
    from safetensors.torch import save
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    meta = {META_KEY: json.dumps({"format": FORMAT, "spec": model.spec.to_dict(), "info": info or {}})}
    return atomic_write_bytes(path, save(state, metadata=meta))


def checkpoint_info(path: str | Path) -> dict[str, Any]:
    """The metadata dict of a peng-geo checkpoint ({} for other files)."""
    _, meta = read_state(path)
    try:
        return json.loads(meta.get(META_KEY, "{}"))
    except ValueError:
        return {}


# ---------------------------------------------------------------------------------------------- single backbones
def _strip_prefix(state: dict[str, torch.Tensor], prefix: str | None) -> dict[str, torch.Tensor]:
    if prefix is None:  # auto: Sample4Geo wraps timm as `model.`, DataParallel adds `module.`
        prefix = ""
        for p in ("module.model.", "module.", "model.", "backbone.", "encoder."):
            if any(k.startswith(p + "stem.0.") for k in state):
                prefix = p
                break
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)} if prefix else dict(state)


def load_backbone(model: CrossViewModel, path: str | Path, *, which: tuple[str, ...] = ("street", "satellite"),
                  prefix: str | None = None, strict: bool = True) -> list[LoadReport]:
    """Load one timm-named ConvNeXt backbone (ImageNet or Sample4Geo) into the chosen encoders of ``model``.
    ``prefix`` is stripped from the file's keys (None: detect ``model.``/``module.``); ``logit_scale`` is taken when
    the file has one; an ImageNet classifier head is ignored (reported)."""
    state, _ = read_state(path)
    scale = state.pop("logit_scale", None)
    state = _strip_prefix(state, prefix)
    reports = []
    for name in which:
        if name not in ("street", "satellite"):
            raise CrossViewError(f"encoder must be 'street' or 'satellite', got {name!r}")
        reports.append(load_into(getattr(model, name), state, str(path), strict=strict, ignore_classifier=True))
    if scale is not None and scale.numel() == 1:
        with torch.no_grad():
            model.logit_scale.copy_(scale.reshape(()))
    return reports


def convert_backbone(src: str | Path, dst: str | Path, spec: ModelSpec | None = None, *,
                     prefix: str | None = None) -> LoadReport:
    """Write a two-encoder peng-geo checkpoint ``dst`` (safetensors) whose street and satellite encoders both hold
    the single backbone of ``src`` (a timm or Sample4Geo ConvNeXt state dict, safetensors or torch file). The
    architecture is inferred from ``src`` unless ``spec`` is given (e.g. to set image sizes)."""
    state, _ = read_state(src)
    if spec is None:
        inferred = infer_spec({"street." + k: v for k, v in _strip_prefix(state, prefix).items()})
        spec = ModelSpec(arch=inferred.arch, embed_dim=inferred.embed_dim)
    model = CrossViewModel(spec)
    report = load_backbone(model, src, prefix=prefix)[0]
    save_model(model, dst, info={"converted_from": str(src), "load_report": report.summary()})
    return report
