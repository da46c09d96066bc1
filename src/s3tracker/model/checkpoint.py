"""Checkpoints: one safetensors file holding tensors and JSON metadata (never a pickle).

Tensors are named `model.<param>` for the network and anything else (optimiser moments,
RNG state) under its own prefix. The metadata holds `format` (FORMAT_VERSION), `kind`,
`config` (the model's config as JSON: a ModelConfig for kind "s3net", or any dataclass with
`to_dict`/`from_dict` that the reader names, e.g. VisibilityConfig for kind "visibility")
and `meta` (free JSON: step, training options...).
"""

from __future__ import annotations

import json
import os
from importlib import resources
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save

from s3tracker.errors import InputError, atomic_output
from s3tracker.model.config import ModelConfig
from s3tracker.model.network import S3Net

FORMAT_VERSION = 1

PACKAGED = {"s3net": "s3_small.safetensors", "fine": "fine.safetensors", "visibility": "visibility.safetensors",
            "report": "visibility_report.safetensors"}
"""The packaged weights of each checkpoint kind (`s3tracker/weights/`), the tracker's defaults
("report": the visibility classifier of the reported flag, a classifier checkpoint too)."""


def packaged(name: str) -> Path:
    """Where the installation keeps the weights file `name` (which may be missing)."""
    return Path(str(resources.files("s3tracker") / "weights" / name))


def torch_device(name: str) -> torch.device:
    """The torch device `name` ("cpu", "cuda", "cuda:1"); `InputError` when CUDA is asked for
    and torch sees none."""
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda asked for, but torch sees no CUDA device")
    return torch.device(name)


def save_checkpoint(path: str | os.PathLike, config: ModelConfig, model_state: dict[str, torch.Tensor],
                    kind: str = "s3net", extra: dict[str, torch.Tensor] | None = None,
                    meta: dict | None = None) -> Path:
    """Write atomically: a crash or a full disk leaves any previous file at `path` intact.
    The bytes are serialised in memory and written to `atomic_output`'s temporary, whose
    name a resumed run knows to remove (safetensors' `save_file` would add a temporary of
    its own, `.tmpXXXXXX`, that a kill mid-save leaves behind)."""
    tensors = {f"model.{k}": v.detach().contiguous().cpu() for k, v in model_state.items()}
    for k, v in (extra or {}).items():
        tensors[k] = v.detach().contiguous().cpu()
    metadata = {"format": str(FORMAT_VERSION), "kind": kind, "config": json.dumps(config.to_dict()),
                "meta": json.dumps(meta or {})}
    path = Path(path)
    try:
        with atomic_output(path) as tmp:
            write_safetensors(tensors, tmp, metadata)
    except OSError as exc:
        raise InputError(f"cannot write checkpoint {path}: {exc.strerror or exc}") from None
    return path


def write_safetensors(tensors: dict[str, torch.Tensor], filename: str | os.PathLike, metadata: dict) -> None:
    """`safetensors.torch.save_file` without its own temporary file: serialise, then write."""
    data = save(tensors, metadata=metadata)
    with open(filename, "wb") as f:
        f.write(data)


def read_checkpoint(path: str | os.PathLike, kind: str = "s3net", config_type: type = ModelConfig
                    ) -> tuple[ModelConfig, dict[str, torch.Tensor], dict[str, torch.Tensor], dict]:
    """-> (config, model state, other tensors, meta). `config_type.from_dict` parses the
    config (ModelConfig unless the kind has its own). `InputError` for a missing, corrupt,
    foreign or future-format file, or one of another kind."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no such checkpoint: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise InputError(f"not a safetensors checkpoint: {path} ({exc})") from None
    if metadata.get("format") != str(FORMAT_VERSION):
        raise InputError(f"checkpoint {path} has format {metadata.get('format')!r}, this s3tracker reads {FORMAT_VERSION}")
    if metadata.get("kind") != kind:
        raise InputError(f"checkpoint {path} holds a '{metadata.get('kind')}' model, expected '{kind}'")
    try:
        config = config_type.from_dict(json.loads(metadata["config"]))
        meta = json.loads(metadata.get("meta", "{}"))
    except (KeyError, TypeError, ValueError, RecursionError) as exc:   # JSONDecodeError is a ValueError
        raise InputError(f"checkpoint {path} has an unreadable config ({exc})") from None
    except InputError as exc:   # a config that parses but does not describe a model this s3tracker builds
        raise InputError(f"checkpoint {path}: {exc}") from None
    model = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    other = {k: v for k, v in tensors.items() if not k.startswith("model.")}
    return config, model, other, meta


def load_state_checked(model: torch.nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Load a state dict, refusing with a clear reason if names or shapes do not match."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = [k for k in own if k in state and tuple(own[k].shape) != tuple(state[k].shape)]
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        if wrong:
            k = wrong[0]
            parts.append(f"{len(wrong)} with wrong shapes (e.g. {k}: {tuple(state[k].shape)} vs {tuple(own[k].shape)})")
        raise InputError(f"checkpoint {source} does not fit the model: " + "; ".join(parts))
    model.load_state_dict(state)


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> S3Net:
    """Build the network described by a checkpoint and load its weights (eval mode)."""
    config, state, _, _ = read_checkpoint(path)
    model = S3Net(config)
    load_state_checked(model, state, str(path))
    return model.to(device).eval()
