"""The s3 tracker: its networks loaded from the packaged checkpoints (or given), and the
registry's flat form `build`."""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
import torch

from s3tracker.errors import InputError
from s3tracker.model.checkpoint import PACKAGED, load_model, packaged, torch_device
from s3tracker.model.network import S3Net
from s3tracker.tracking.base import Tracker
from s3tracker.tracking.s3.frame import Networks
from s3tracker.tracking.s3.options import S3Options
from s3tracker.tracking.s3.session import S3Session
from s3tracker.tracking.s3.support_grid import SPARSE_QUERIES, SupportGridSession

DEFAULT_CHECKPOINT, DEFAULT_FINE, DEFAULT_VISIBILITY, DEFAULT_REPORT = (
    PACKAGED["s3net"], PACKAGED["fine"], PACKAGED["visibility"], PACKAGED["report"])
BACKENDS = ("torch", "onnxruntime")


def installed_weights(name: str, what: str, instead: str) -> Path:
    """The packaged weights `name`; `InputError` if the installation lacks them, saying what
    to do `instead` (a tracker without the stage is another tracker: it is asked for
    explicitly, e.g. "run without it with S3Options(fine=False)")."""
    path = packaged(name)
    if not path.is_file():
        raise InputError(f"the packaged {what} is missing from the installation ({path}): reinstall, give its "
                         f"checkpoint, or {instead}")
    return path


def default_checkpoint() -> Path:
    """The tracker checkpoint shipped in the package (trained by the recipe in docs/training.md)."""
    path = packaged(DEFAULT_CHECKPOINT)
    if not path.is_file():
        raise InputError(f"the default checkpoint is missing from the installation: {path}")
    return path


class S3Tracker(Tracker):
    """The model tracker. Everything after the checkpoint is keyword-only:

        S3Tracker.load(device="cuda", options=S3Options(refine=True))

    checkpoint: the coarse network (default: the packaged one); visibility_checkpoint,
    fine_checkpoint: the classifier and the fine stage (default: the packaged ones);
    report_checkpoint: the classifier of the reported flag (`visible`, `visible_prob`; it
    moves no position; default: the packaged reporter, or with a visibility_checkpoint of
    one's own, that classifier); model, fine_net: networks already in memory instead of the
    checkpoints. backend "onnxruntime": the networks run as ONNX graphs on ONNX Runtime's CPU
    provider (`s3tracker export --onnx`; from the export in folder `onnx`, by default one made
    now in a temporary folder), the tracking logic unchanged (docs/onnx.md)."""

    name = "s3"

    def __init__(self, checkpoint: str | Path | None = None, *, device: str = "cpu",
                 visibility_checkpoint: str | Path | None = None, fine_checkpoint: str | Path | None = None,
                 report_checkpoint: str | Path | None = None, options: S3Options = S3Options(),
                 model: S3Net | None = None,
                 fine_net: torch.nn.Module | None = None, backend: str = "torch", onnx: str | Path | None = None):
        if not isinstance(options, S3Options):
            raise InputError(f"options must be an S3Options, got {type(options).__name__}")
        if backend not in BACKENDS:
            raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if backend == "torch" and onnx is not None:
            raise InputError("an ONNX export folder is read by backend 'onnxruntime' only")
        if backend == "onnxruntime" and (model is not None or fine_net is not None):
            raise InputError("networks in memory run on backend 'torch' only")
        self.options, self.backend = options, backend
        self.device = torch_device(device)
        report = report_checkpoint or visibility_checkpoint          # None: the packaged reporter
        shared = report is not None and Path(report) == Path(visibility_checkpoint or packaged(DEFAULT_VISIBILITY))
        if backend == "onnxruntime":
            if self.device.type != "cpu":
                raise InputError("backend 'onnxruntime' runs on the CPU: leave the device at cpu")
            model, fine_net, classifier, reporter = _onnx_networks(onnx, checkpoint, fine_checkpoint,
                                                                   visibility_checkpoint, report_checkpoint, shared)
        self.model = model.eval() if model is not None else load_model(checkpoint or default_checkpoint(), self.device)
        self.fine = None
        if options.fine_stage.fine:
            from s3tracker.model.fine import FineMatcher, load_fine

            if fine_net is None:
                path = fine_checkpoint or installed_weights(DEFAULT_FINE, "fine stage",
                                                            "run without it with S3Options(fine=False)")
                fine_net = load_fine(path, self.device)
            self.fine = FineMatcher(fine_net, tolerance=options.rule.direct_tolerance,
                                    recentre=options.fine_stage.recentre)
        self.classifier = self.reporter = None
        if options.check.visibility and backend == "onnxruntime":
            self.classifier, self.reporter = classifier, reporter
        elif options.check.visibility:
            from s3tracker.model.visibility import load_visibility

            path = visibility_checkpoint or installed_weights(DEFAULT_VISIBILITY, "visibility classifier",
                                                              "run without it with S3Options(visibility=False)")
            self.classifier = load_visibility(path, self.device).for_inference()
            if not shared:
                report = report or installed_weights(DEFAULT_REPORT, "reported flag's classifier",
                                                     "give one with report_checkpoint")
                self.reporter = load_visibility(report, self.device).for_inference()

    @classmethod
    def load(cls, checkpoint: str | Path | None = None, *, device: str = "cpu",
             visibility_checkpoint: str | Path | None = None, fine_checkpoint: str | Path | None = None,
             report_checkpoint: str | Path | None = None, options: S3Options = S3Options(),
             backend: str = "torch", onnx: str | Path | None = None) -> "S3Tracker":
        """From checkpoint files only (the packaged ones by default); the same keywords as
        `S3Tracker(...)`, less the in-memory networks."""
        return cls(checkpoint, device=device, visibility_checkpoint=visibility_checkpoint,
                   fine_checkpoint=fine_checkpoint, report_checkpoint=report_checkpoint, options=options,
                   backend=backend, onnx=onnx)

    def networks(self) -> Networks:
        return Networks(self.model, self.fine, self.classifier, self.device, self.reporter)

    def online(self, queries: np.ndarray) -> S3Session | SupportGridSession:
        make = partial(S3Session, self.networks(), self.options)
        grid, sparse = self.options.neighbours.support_grid, len(np.reshape(queries, (-1, 3))) < SPARSE_QUERIES
        return SupportGridSession(make, queries, grid) if grid and sparse and self.options.neighbours.support \
            else make(queries)


def build(checkpoint: str | Path | None = None, *, device: str = "cpu",
          visibility_checkpoint: str | Path | None = None, fine_checkpoint: str | Path | None = None,
          report_checkpoint: str | Path | None = None, backend: str = "torch", onnx: str | Path | None = None,
          **options) -> S3Tracker:
    """The registry's (and `make_tracker`'s) flat form: `S3Tracker.load`'s keywords plus any
    `S3Options` keyword (`build(refine=True, max_anchors=0)`); `InputError` for a keyword that
    is neither."""
    return S3Tracker.load(checkpoint, device=device, visibility_checkpoint=visibility_checkpoint,
                          fine_checkpoint=fine_checkpoint, report_checkpoint=report_checkpoint,
                          options=S3Options(**options), backend=backend, onnx=onnx)


def _onnx_networks(folder, checkpoint, fine_checkpoint, visibility_checkpoint, report_checkpoint, shared) -> tuple:
    """(coarse, fine, classifier, reporter) ONNX Runtime stand-ins from the export in `folder`,
    checked against the checkpoints (reporter None where it is `shared` with the classifier, as
    on torch); with no folder, an export made now into a temporary folder (removed when the
    process ends)."""
    from s3tracker.model.onnx_runtime import OnnxFineNet, OnnxS3Net, OnnxVisibilityNet

    if folder is None:
        import atexit
        import shutil
        import tempfile

        from s3tracker.model.onnx_export import export_onnx

        root = Path(tempfile.mkdtemp(prefix="s3tracker-onnx-"))
        atexit.register(shutil.rmtree, root, ignore_errors=True)
        folder = root / "export"
        export_onnx(folder, checkpoint, fine_checkpoint, visibility_checkpoint, report_checkpoint)
    return (OnnxS3Net(folder, checkpoint), OnnxFineNet(folder, fine_checkpoint),
            OnnxVisibilityNet(folder, visibility_checkpoint),
            None if shared else OnnxVisibilityNet(folder, report_checkpoint or visibility_checkpoint, graph="report"))
