"""ONNX Runtime runners of an export folder (`s3tracker export --onnx DIR`): stand-ins for the
tracker's torch networks with the same calls, torch tensors in and out, run by ONNX
Runtime's CPU execution provider.

- `OnnxS3Net(DIR, checkpoint)`: `.encode(images)`, `.pair(e0, e1)`, `.config` (for
  `S3Tracker(model=...)`: `Encoding.get`, `LazyPair.__call__`).
- `OnnxFineNet(DIR, fine_checkpoint)`: `net(patches)`, `.scale`, `.config` (for
  `FineMatcher(net)`, hence `S3Tracker(fine_net=...)` and the stereo disparity).
- `OnnxVisibilityNet(DIR, visibility_checkpoint)`: `net(ref, cur)`, `.probability(ref, cur)`,
  `.patch_size`, `.config` (for `S3Tracker.classifier`: `Looks.classify`).

Each runner checks the export before it loads a graph (`onnx_manifest`): the manifest, each
file's sha256, and that the graph came from the given checkpoint (default: the packaged
weights, as the torch loaders'); any refusal is one `InputError`. Outputs go to the input's
device; inputs are read as float32 on the CPU.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from s3tracker.errors import InputError
from s3tracker.model.config import ModelConfig
from s3tracker.model.fine import FineConfig
from s3tracker.model.onnx_manifest import GRAPHS, graph_files, packaged_weights, read_manifest, require
from s3tracker.model.visibility import VisibilityConfig

PURPOSE = "the onnxruntime backend"


def session_options(ort, threads: int | None = None):
    """ONNX Runtime session options: `threads` intra-op threads (default: torch's count, so
    one setting governs both libraries), one inter-op thread, and no spin-waiting between
    calls (the tracker runs torch and numpy between graphs, on the same cores)."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads or torch.get_num_threads()
    opts.inter_op_num_threads = 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.log_severity_level = 3
    return opts


def _array(t: torch.Tensor) -> np.ndarray:
    """A tensor as a C-contiguous float32 numpy array on the CPU (channels_last inputs included)."""
    return np.ascontiguousarray(t.detach().to("cpu", torch.float32).numpy())


class OnnxGraph:
    """One graph `name` (`GRAPHS`) of export folder `folder`, checked against the manifest and
    against `checkpoint` (default: the packaged weights of its kind), in an ONNX Runtime
    CPU session. `info`: its config JSON (`onnx_export.export_onnx` writes it)."""

    def __init__(self, folder: str | os.PathLike, name: str, checkpoint: str | os.PathLike | None = None,
                 threads: int | None = None):
        ort = require("onnxruntime", PURPOSE)
        spec = GRAPHS[name]
        path, self.info = graph_files(folder, read_manifest(folder), name, checkpoint or packaged_weights(spec.kind))
        try:
            self.session = ort.InferenceSession(str(path), session_options(ort, threads),
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:      # onnxruntime's own exception types (Fail, InvalidGraph, ...)
            raise InputError(f"ONNX Runtime cannot load {path} ({str(exc).splitlines()[0][:200]}): export again "
                             f"with s3tracker export --onnx {folder}") from None
        self.inputs = [i.name for i in self.session.get_inputs()]
        outputs = [o.name for o in self.session.get_outputs()]
        if self.inputs != list(spec.inputs) or outputs != list(spec.outputs):
            raise InputError(f"{path} takes {self.inputs} -> {outputs}, not the {name} graph's "
                             f"{list(spec.inputs)} -> {list(spec.outputs)}: export again with s3tracker export --onnx {folder}")
        self.path = path

    def config(self, cls: type):
        """The graph's network config parsed by `cls.from_dict` (its checks); `InputError` otherwise."""
        try:
            return cls.from_dict(self.info["config"])
        except (KeyError, TypeError) as exc:
            raise InputError(f"{self.path.with_suffix('.json')} has no network config ({exc})") from None
        except InputError as exc:
            raise InputError(f"{self.path.with_suffix('.json')}: {exc}") from None

    def run(self, *tensors: torch.Tensor) -> list[torch.Tensor]:
        """The graph's outputs for inputs `tensors` (in the order of its inputs), as float32
        tensors on the first input's device."""
        out = self.session.run(None, {k: _array(t) for k, t in zip(self.inputs, tensors)})
        return [torch.from_numpy(a).to(tensors[0].device) for a in out]


class OnnxS3Net:
    """`S3Net`'s tracking calls from an export's encoder and pair graphs.

    folder: the export; checkpoint: the coarse checkpoint it must come from (default: the
    packaged one); threads: ONNX Runtime intra-op threads (default: torch's)."""

    def __init__(self, folder: str | os.PathLike, checkpoint: str | os.PathLike | None = None, *,
                 threads: int | None = None):
        self.encoder = OnnxGraph(folder, "encoder", checkpoint, threads)
        self.pair_graph = OnnxGraph(folder, "pair", checkpoint, threads)
        self.config: ModelConfig = self.encoder.config(ModelConfig)
        self.pair_shape = tuple(self.pair_graph.info["inputs"]["e0"])

    def eval(self) -> "OnnxS3Net":
        return self

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) float in [0, 1] -> (B, d, H/stride, W/stride) CNN features + positions."""
        return self.encoder.run(images)[0]

    def pair(self, e0: torch.Tensor, e1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encoded frames (1, d, h, w) each, h x w the config's working size / stride ->
        transformed features of the pair, same shapes. `ValueError` for other shapes (the
        graph's windows are fixed at export)."""
        if tuple(e0.shape) != self.pair_shape or tuple(e1.shape) != self.pair_shape:
            raise ValueError(f"the ONNX pair graph takes two {self.pair_shape} encodings, got "
                             f"{tuple(e0.shape)} and {tuple(e1.shape)}")
        g0, g1 = self.pair_graph.run(e0, e1)
        return g0, g1

    def __call__(self, img0: torch.Tensor, img1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.pair(self.encode(img0), self.encode(img1))


class OnnxFineNet:
    """`FineNet` from an export's fine graph: net(patches (n, 3, S, S')) -> unit descriptors
    (n, dim, S, S'); `.scale` the softmax scale of cosine similarities; `.config`.
    `fine_checkpoint`: the fine checkpoint it must come from (default: the packaged one)."""

    def __init__(self, folder: str | os.PathLike, fine_checkpoint: str | os.PathLike | None = None, *,
                 threads: int | None = None):
        self.graph = OnnxGraph(folder, "fine", fine_checkpoint, threads)
        self.config: FineConfig = self.graph.config(FineConfig)
        log_scale = self.graph.info.get("log_scale")
        if isinstance(log_scale, bool) or not isinstance(log_scale, (int, float)):
            raise InputError(f"{self.graph.path.with_suffix('.json')} has no log_scale: export again with "
                             f"s3tracker export --onnx {folder}")
        self.scale = torch.tensor(float(log_scale), dtype=torch.float32).exp()

    def eval(self) -> "OnnxFineNet":
        return self

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Patches (B, 3, H, W) float in [0, 1] -> unit descriptors (B, dim, H, W), one per sample."""
        return self.graph.run(x)[0]


class OnnxVisibilityNet:
    """`VisibilityNet` from an export's classifier graph (`graph` "visibility", or "report" for
    the reported flag's): net(ref, cur (B, 3, P, P) in [0, 1]) -> (B,) logits, `.probability`,
    `.patch_size`, `.config`. `visibility_checkpoint`: the classifier checkpoint it must come
    from (default: the graph's packaged one)."""

    def __init__(self, folder: str | os.PathLike, visibility_checkpoint: str | os.PathLike | None = None, *,
                 graph: str = "visibility", threads: int | None = None):
        self.graph = OnnxGraph(folder, graph, visibility_checkpoint, threads)
        self.config: VisibilityConfig = self.graph.config(VisibilityConfig)
        self.patch_size = self.config.patch_size

    def eval(self) -> "OnnxVisibilityNet":
        return self

    def __call__(self, ref: torch.Tensor, cur: torch.Tensor) -> torch.Tensor:
        p = self.patch_size
        if ref.shape != cur.shape or ref.dim() != 4 or ref.shape[1:] != (3, p, p):
            raise ValueError(f"expected ref and cur of shape (B, 3, {p}, {p}), got {tuple(ref.shape)} and {tuple(cur.shape)}")
        return self.graph.run(ref, cur)[0]

    def probability(self, ref: torch.Tensor, cur: torch.Tensor, chunk: int = 256) -> torch.Tensor:
        """(B,) probability of being visible, evaluated in chunks of `chunk` pairs."""
        if len(ref) == 0:
            return torch.zeros(0, device=ref.device)
        return torch.cat([torch.sigmoid(self(r, c)) for r, c in zip(ref.split(chunk), cur.split(chunk))])

