"""Export the s3 tracker's networks as ONNX graphs (`s3tracker export --onnx DIR`).

Graphs (`onnx_manifest.GRAPHS`), each the call the tracker makes of its torch module:
- encoder: `S3Net.encode`, image (batch, 3, H, W) in [0, 1] -> (batch, d, H/stride, W/stride);
  batch, H and W dynamic (the tracker gives one frame at the config's `image_size`).
- pair: `S3Net.pair`, encodings (1, d, h, w) x 2 -> transformed (1, d, h, w) x 2, shapes
  fixed to the config's working size (the shifted-window masks are constants of it).
- fine: `FineNet`, patches (n, 3, S, S') -> unit descriptors (n, dim, S, S'); n, S, S' dynamic
  (`FineMatcher` asks for windows of two sizes, the stereo disparity for others).
- visibility: `VisibilityNet`, ref, cur (n, 3, P, P) -> logits (n,); n dynamic.
- report: the same network with the reported flag's weights (`S3Tracker`'s reporter).

The TorchScript-based exporter (`torch.onnx.export(..., dynamo=False)`) writes them: it
needs only the `onnx` package, exports these networks in seconds, and traces with real
tensors (the dynamo exporter's fake tensors would land in the transformer's cached masks).
After writing, each graph is run with ONNX Runtime on fixed inputs and must give the torch
module's outputs within `TOLERANCE`, or nothing is written.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import warnings
from importlib import metadata
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch import nn

from s3tracker.errors import InputError
from s3tracker.model.checkpoint import load_model
from s3tracker.model.fine import MARGIN, FineMatcher, load_fine
from s3tracker.model.network import S3Net
from s3tracker.model.onnx_manifest import (
    FORMAT_VERSION, GRAPHS, MANIFEST, OPSET, TOLERANCE, checkpoint_sha256, packaged_weights, require, sha256_file)
from s3tracker.model.visibility import load_visibility


class _Encode(nn.Module):
    """S3Net.encode as a module's forward (what the exporter traces)."""

    def __init__(self, net: S3Net):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.net.encode(image)


class _Pair(nn.Module):
    """S3Net.pair as a module's forward."""

    def __init__(self, net: S3Net):
        super().__init__()
        self.net = net

    def forward(self, e0: torch.Tensor, e1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.net.pair(e0, e1)


def _shapes(shapes: dict[str, tuple], sizes: dict[str, int]) -> dict[str, list]:
    """A spec's shapes with the names in `sizes` resolved to ints; the rest stay dynamic axes."""
    return {k: [sizes.get(a, a) if isinstance(a, str) else a for a in s] for k, s in shapes.items()}


def _rand(generator: torch.Generator, *shape: int) -> torch.Tensor:
    return torch.rand(*shape, generator=generator)


def export_onnx(out: str | os.PathLike, checkpoint: str | os.PathLike | None = None,
                fine_checkpoint: str | os.PathLike | None = None,
                visibility_checkpoint: str | os.PathLike | None = None,
                report_checkpoint: str | os.PathLike | None = None) -> Path:
    """Write the graphs, their configs and the manifest into folder `out` (created, or an
    earlier export there replaced; written into a temporary folder beside it and renamed, so
    a failure leaves whatever was at `out` as it was). Checkpoints default to the packaged
    weights, the reporter's as `S3Tracker`'s does (with a visibility_checkpoint of one's own,
    that classifier). -> the manifest's path. `InputError` for a bad checkpoint, an output
    that cannot be written, the `onnx`/`onnxruntime` packages missing, or a graph that
    differs from its torch module by more than `TOLERANCE`."""
    onnx = require("onnx", "the ONNX export")
    require("onnxruntime", "the ONNX export's check")
    sources = {"s3net": Path(checkpoint) if checkpoint else packaged_weights("s3net"),
               "fine": Path(fine_checkpoint) if fine_checkpoint else packaged_weights("fine"),
               "visibility": Path(visibility_checkpoint) if visibility_checkpoint else packaged_weights("visibility")}
    sources["report"] = Path(report_checkpoint or visibility_checkpoint or packaged_weights("report"))
    with atomic_folder(out) as tmp:          # checks the output first: nothing is loaded for a bad one
        net, fine = load_model(sources["s3net"]), load_fine(sources["fine"])
        vis, report = load_visibility(sources["visibility"]), load_visibility(sources["report"])
        digests = {kind: checkpoint_sha256(path) for kind, path in sources.items()}
        cases = _graph_cases(net, fine, vis, report)
        manifest = {"format": FORMAT_VERSION, "opset": OPSET, "versions": _versions(onnx), "graphs": {}}
        for name, (module, examples, sizes, config, extra) in cases.items():
            spec = GRAPHS[name]
            path = tmp / f"{name}.onnx"
            _export_graph(module, examples[0], spec.inputs, spec.outputs, sizes, path)
            onnx.checker.check_model(str(path))
            _check(path, module, list(spec.inputs), examples, name)
            info = {"graph": name, "kind": spec.kind, "config": config.to_dict(), **extra,
                    "checkpoint": {"file": sources[spec.kind].name, "sha256": digests[spec.kind]},
                    "inputs": _shapes(spec.inputs, sizes), "outputs": _shapes(spec.outputs, sizes)}
            (tmp / f"{name}.json").write_text(json.dumps(info, indent=1) + "\n")
            manifest["graphs"][name] = {"onnx": path.name, "onnx_sha256": sha256_file(path),
                                        "config": f"{name}.json", "config_sha256": sha256_file(tmp / f"{name}.json"),
                                        "checkpoint_sha256": digests[spec.kind]}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    return Path(out) / MANIFEST


def _graph_cases(net: S3Net, fine: nn.Module, vis: nn.Module, report: nn.Module) -> dict[str, tuple]:
    """Per graph: (module to trace, example inputs (the first traced, all checked), sizes that
    resolve its spec's fixed axes, its network config, extra config entries)."""
    g = torch.Generator().manual_seed(26)
    cfg = net.config
    h, w = cfg.image_size
    with torch.inference_mode():
        e0, e1 = (net.encode(_rand(g, 1, 3, h, w)).clone() for _ in range(2))
    matcher = FineMatcher(fine)
    sides = [2 * r + 1 + 2 * MARGIN for r in (matcher.radius, matcher.back_radius)]   # the windows it asks for
    p = vis.patch_size
    pairs = [(_rand(g, 4, 3, p, p), _rand(g, 4, 3, p, p)), (_rand(g, 1, 3, p, p), _rand(g, 1, 3, p, p))]
    half = (h // 2 // cfg.stride * cfg.stride, w // 2 // cfg.stride * cfg.stride)
    return {
        "encoder": (_Encode(net), [(_rand(g, 1, 3, h, w),), (_rand(g, 2, 3, *half),)], {"d": cfg.dim}, cfg, {}),
        "pair": (_Pair(net), [(e0, e1)], {"d": cfg.dim, "h": e0.shape[2], "w": e0.shape[3]}, cfg, {}),
        "fine": (fine, [(_rand(g, 5, 3, sides[0], sides[0]),), (_rand(g, 2, 3, sides[1], sides[1]),),
                        (_rand(g, 1, 3, sides[1], sides[0]),)],
                 {"d": fine.config.dim}, fine.config, {"log_scale": float(fine.log_scale.detach())}),
        "visibility": (vis, pairs, {"p": p}, vis.config, {}),
        "report": (report, pairs, {"p": report.patch_size}, report.config, {}),
    }


def _export_graph(module: nn.Module, example: tuple[torch.Tensor, ...], inputs: dict[str, tuple],
                  outputs: dict[str, tuple], sizes: dict[str, int], path: Path) -> None:
    """Trace `module` on `example` into the ONNX file `path`; the axes of the spec's shapes
    named by strings that `sizes` does not resolve are dynamic."""
    shapes = {**_shapes(inputs, sizes), **_shapes(outputs, sizes)}
    dynamic = {k: {i: a for i, a in enumerate(s) if isinstance(a, str)} for k, s in shapes.items()}
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")          # TracerWarnings on Python-level shape checks; checked after
        torch.onnx.export(module.eval(), example, str(path), input_names=list(inputs), output_names=list(outputs),
                          dynamic_axes={k: v for k, v in dynamic.items() if v}, opset_version=OPSET, dynamo=False)


def _check(path: Path, module: nn.Module, names: list[str], examples: list[tuple[torch.Tensor, ...]],
           name: str) -> None:
    """`InputError` unless the graph at `path` gives module's outputs within TOLERANCE on
    every example."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for example in examples:
        with torch.inference_mode():
            want = module(*example)
        want = (want,) if isinstance(want, torch.Tensor) else want
        got = session.run(None, {k: v.numpy() for k, v in zip(names, example)})
        err = max(float(np.abs(a - b.numpy()).max()) for a, b in zip(got, want))
        if not err <= TOLERANCE:
            raise InputError(f"the exported {name} graph differs from its torch module by {err:.3g} (more than "
                             f"{TOLERANCE:g}) on inputs {[tuple(t.shape) for t in example]}: this torch "
                             f"({torch.__version__}) exports it wrongly; nothing was written")


def _versions(onnx) -> dict[str, str]:
    try:
        own = metadata.version("s3tracker")
    except metadata.PackageNotFoundError:
        own = "unknown"
    return {"s3tracker": own, "torch": torch.__version__, "onnx": onnx.__version__}


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder beside `path`; if the block succeeds it becomes `path` (an
    earlier ONNX export there, or an empty folder, is replaced), otherwise it is removed and
    `path` is left as it was. `InputError` when `path`'s parent is missing or not writable,
    or `path` is a file or a folder holding something other than an export."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"output folder does not exist: {parent}")
    if path.exists() and not path.is_dir():
        raise InputError(f"output path is a file, not a folder: {path}")
    if path.is_dir() and any(path.iterdir()) and not (path / MANIFEST).is_file():
        raise InputError(f"{path} holds files and is not an ONNX export (no {MANIFEST}): choose a new or empty folder")
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=parent))
    except OSError as exc:
        raise InputError(f"cannot write in output folder {parent}: {exc.strerror or exc}") from None
    old = None
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=parent))
            os.replace(path, old)            # onto the empty folder just made: the old export moves aside
        os.replace(tmp, path)
    except OSError as exc:
        if old is not None and not path.exists() and any(old.iterdir()):
            os.replace(old, path)            # put the earlier export back
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        for leftover in (tmp, old):
            if leftover is not None and leftover.exists():
                shutil.rmtree(leftover, ignore_errors=True)
