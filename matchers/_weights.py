"""Finding local weight files without the network and without importing torch.

Lookup order for one weights file: the config value, then an environment variable, then the torch hub cache
(``$TORCH_HOME/hub/checkpoints/<file name kornia would download>``). The first source that is *set* decides: a
config path or env var that points at a missing file is an error naming that path, never a silent fall-through to
another file. When nothing is set and the cache lacks the file, the reason says which file to put where.
"""
from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path


def torch_hub_checkpoints_dir() -> Path:
    """``torch.hub.get_dir() / "checkpoints"``, computed as torch does (TORCH_HOME, else XDG_CACHE_HOME/torch, else
    ~/.cache/torch) so that availability checks need not import torch."""
    torch_home = os.environ.get("TORCH_HOME")
    if not torch_home:
        torch_home = os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "torch")
    return Path(os.path.expanduser(torch_home)) / "hub" / "checkpoints"


@dataclass(frozen=True)
class WeightsSpec:
    """One weights file a matcher needs.

    Attributes:
        label: human name, e.g. "LoFTR outdoor weights".
        config_key: the matcher config key that can name the file, e.g. "weights".
        env_var: the environment variable that can name the file.
        cache_name: the file name in the torch hub cache (what kornia's download would create).
        url: where a user can download it by hand (for the message only; never fetched).
    """

    label: str
    config_key: str
    env_var: str
    cache_name: str
    url: str


def find_weights(spec: WeightsSpec, config_value: str | os.PathLike | None) -> Path | str:
    """The weights path, or a reason string saying which file to put where."""
    if config_value is not None:
        path = Path(config_value).expanduser()
        return path if path.is_file() else f"{spec.label}: config {spec.config_key}={str(path)!r} is not a file"
    env_value = os.environ.get(spec.env_var)
    if env_value:
        path = Path(env_value).expanduser()
        return path if path.is_file() else f"{spec.label}: env var {spec.env_var}={env_value!r} is not a file"
    cached = torch_hub_checkpoints_dir() / spec.cache_name
    if cached.is_file():
        return cached
    return (f"{spec.label} not found: put {spec.cache_name} (download: {spec.url}) into {cached.parent}/, "
            f"or set {spec.env_var}=/path/to/file, or pass {spec.config_key}='/path/to/file'")


def missing_modules(*names: str) -> list[str]:
    """The top-level modules among ``names`` that cannot be imported (checked without importing them)."""
    return [name for name in names if importlib.util.find_spec(name) is None]


__all__ = ["WeightsSpec", "find_weights", "missing_modules", "torch_hub_checkpoints_dir"]
