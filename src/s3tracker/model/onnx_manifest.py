"""The ONNX export's folder: which graphs it holds, their files, and the manifest that ties
each graph to the safetensors weights it came from.

An export folder DIR (`s3tracker export --onnx DIR`, `onnx_export.export_onnx`) holds, per
graph NAME in `GRAPHS`: NAME.onnx (the graph, weights inside) and NAME.json (the network's
config, the source checkpoint's sha256, the graph's inputs and outputs), plus
manifest.json: the format, the versions that wrote it, and per graph the sha256 of its
.onnx and .json and of its source checkpoint. `read_manifest` checks all of it before a
runner (`onnx_runtime`) loads a graph; every refusal is an `InputError` with one line.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

from s3tracker.errors import InputError
from s3tracker.model.checkpoint import PACKAGED, packaged

MANIFEST = "manifest.json"
FORMAT_VERSION = 1
OPSET = 17
"""The ONNX opset of the graphs (17: the first with LayerNormalization)."""

TOLERANCE = 1e-4
"""The largest absolute difference an exported graph may show against its torch module."""

INSTALL_HINT = "pip install -e '.[onnx]' (or pip install onnx onnxruntime)"


@dataclass(frozen=True)
class GraphSpec:
    """One exported network: name (its files are NAME.onnx, NAME.json); kind, the checkpoint
    kind its weights come from; inputs, outputs: tensor names, each with its shape (ints
    fixed, strings dynamic axes; "d", "h", "w" resolved from the config at export)."""

    name: str
    kind: str
    inputs: dict[str, tuple]
    outputs: dict[str, tuple]


GRAPHS: dict[str, GraphSpec] = {
    # S3Net.encode: working-size frame -> CNN features + sine positions (stride 4 or 8).
    "encoder": GraphSpec("encoder", "s3net", {"image": ("batch", 3, "height", "width")},
                         {"features": ("batch", "d", "height/stride", "width/stride")}),
    # S3Net.pair: the pair transformer over two encodings of the working size (fixed shapes).
    "pair": GraphSpec("pair", "s3net", {"e0": (1, "d", "h", "w"), "e1": (1, "d", "h", "w")},
                      {"g0": (1, "d", "h", "w"), "g1": (1, "d", "h", "w")}),
    # FineNet: patches of the full-resolution frame -> unit descriptors, one per sample.
    "fine": GraphSpec("fine", "fine", {"patches": ("n", 3, "height", "width")},
                      {"features": ("n", "d", "height", "width")}),
    # VisibilityNet: reference and current patches -> one visibility logit per point.
    "visibility": GraphSpec("visibility", "visibility", {"ref": ("n", 3, "p", "p"), "cur": ("n", 3, "p", "p")},
                            {"logits": ("n",)}),
    # The same network with the reported flag's weights.
    "report": GraphSpec("report", "report", {"ref": ("n", 3, "p", "p"), "cur": ("n", 3, "p", "p")},
                        {"logits": ("n",)}),
}

FLAGS = {"s3net": "--checkpoint", "fine": "--fine-checkpoint", "visibility": "--visibility-checkpoint",
         "report": "--report-checkpoint"}
"""The `s3tracker export` option that names each kind's checkpoint."""


def packaged_weights(kind: str) -> Path:
    """The packaged checkpoint of `kind` ("s3net", "fine", "visibility", "report"); `InputError` if
    the installation lacks it."""
    path = packaged(PACKAGED[kind])
    if not path.is_file():
        raise InputError(f"the packaged {kind} weights are missing from the installation ({path}): reinstall, "
                         "or give the checkpoint")
    return path


def require(module: str, purpose: str) -> ModuleType:
    """Import `module` (onnx, onnxruntime) or refuse with the install line, as an `InputError`."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise InputError(f"{purpose} needs the '{module}' package, which is not installed: {INSTALL_HINT}") from None


def sha256_file(path: str | os.PathLike) -> str:
    """The hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def checkpoint_sha256(path: str | os.PathLike) -> str:
    """sha256 of a checkpoint file; `InputError` if it is not there."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no such checkpoint: {path}")
    try:
        return sha256_file(path)
    except OSError as exc:
        raise InputError(f"cannot read checkpoint {path}: {exc.strerror or exc}") from None


def _again(folder: Path) -> str:
    return f"export again with s3tracker export --onnx {folder}"


def read_manifest(folder: str | os.PathLike) -> dict:
    """The manifest of export folder `folder`, checked: it exists, parses, has this format
    and lists every graph of `GRAPHS`. The graphs' own files are checked by `graph_files`."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"no ONNX export at {folder} (no such folder): write one with "
                         f"s3tracker export --onnx {folder}")
    path = folder / MANIFEST
    if not path.is_file():
        raise InputError(f"{folder} is not an ONNX export (it has no {MANIFEST}): write one with "
                         f"s3tracker export --onnx {folder}")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InputError(f"{path} is unreadable ({exc}): {_again(folder)}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_VERSION:
        found = manifest.get("format") if isinstance(manifest, dict) else None
        raise InputError(f"{path} has format {found!r}, this s3tracker reads {FORMAT_VERSION}: {_again(folder)}")
    graphs = manifest.get("graphs")
    missing = [n for n in GRAPHS if not isinstance(graphs, dict) or not isinstance(graphs.get(n), dict)]
    if missing:
        raise InputError(f"{path} lists no {', '.join(missing)} graph: {_again(folder)}")
    return manifest


def graph_files(folder: str | os.PathLike, manifest: dict, name: str,
                checkpoint: str | os.PathLike) -> tuple[Path, dict]:
    """Graph `name` of an export whose manifest is `manifest` -> (its .onnx path, its config
    JSON), after checking that both files are there and match the manifest's sha256, and
    that the graph came from `checkpoint` (its sha256 is the one the export recorded);
    `InputError` naming the file otherwise."""
    folder, entry = Path(folder), manifest["graphs"][name]
    paths = {}
    for key in ("onnx", "config"):
        rel = entry.get(key)
        if not isinstance(rel, str) or Path(rel).name != rel:
            raise InputError(f"{folder / MANIFEST} names no {key} file for the {name} graph: {_again(folder)}")
        path = paths[key] = folder / rel
        if not path.is_file():
            raise InputError(f"{path} is missing: {_again(folder)}")
        if sha256_file(path) != entry.get(f"{key}_sha256"):
            raise InputError(f"{path} does not match its checksum in {MANIFEST} (changed or corrupt): {_again(folder)}")
    try:
        config = json.loads(paths["config"].read_text())
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InputError(f"{paths['config']} is unreadable ({exc}): {_again(folder)}") from None
    want, have = entry.get("checkpoint_sha256"), checkpoint_sha256(checkpoint)
    if have != want:
        flag = FLAGS[GRAPHS[name].kind]
        raise InputError(f"the {name} graph in {folder} was exported from other weights than {checkpoint} "
                         f"(sha256 {str(want)[:12]}... vs {have[:12]}...): {_again(folder)} {flag} {checkpoint}")
    return paths["onnx"], config
