"""The `s3tracker` command line: track, evaluate, make-data, train, train-visibility, serve.

Every subcommand and its parsing live here; each command imports what it runs only when
it runs, so `s3tracker --help` and `s3tracker track --tracker lk` never load torch."""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from collections.abc import Callable

from s3tracker.data import seeds
from s3tracker.errors import InputError
from s3tracker.train.options import VAL_SEED, VisibilityOptions


def parse_size(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H) pixels; the argparse type of every --size option."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 1280x1024, got '{text}'") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"size too small: {text}")
    return w, h


def _count(low: int):
    """An argparse type: an integer >= low."""
    def integer(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got '{text}'") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value
    return integer


def _real(accept: Callable[[float], bool], requirement: str):
    """An argparse type: a number for which accept(value) holds ("must be <requirement>" otherwise)."""
    def number(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
        if not accept(value):
            raise argparse.ArgumentTypeError(f"must be {requirement}, got {text}")
        return value
    return number


_learning_rate = _real(lambda v: math.isfinite(v) and v > 0, "a positive finite number")
_probability = _real(lambda v: 0.0 <= v <= 1.0, "a probability in [0, 1]")


class _Defaults(argparse.HelpFormatter):
    """Help lines that end with the option's default, unless it has none (None, a flag off)
    or the line already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)".lstrip()


OPTION_HELP = ("a tracker setting, repeatable, value in JSON: for the s3 trackers any S3Options field "
               "(e.g. appearance_lag=0, refind_frames=5; docs/usage.md), for lk its keywords (e.g. win_size=31)")


def _checkpoint_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """--checkpoint, --fine-checkpoint, --visibility-checkpoint and --report-checkpoint, `what`
    they are for."""
    p.add_argument("--checkpoint", help=f"coarse model checkpoint (.safetensors) {what} (default: the packaged one)")
    p.add_argument("--fine-checkpoint", help=f"fine-stage checkpoint (train --stage fine) {what} (default: the "
                                             "packaged one)")
    p.add_argument("--visibility-checkpoint", help=f"visibility classifier checkpoint {what} (default: the "
                                                   "packaged one)")
    p.add_argument("--report-checkpoint", help=f"the reported flag's classifier checkpoint {what} (default: the "
                                               "packaged one, or --visibility-checkpoint's where that is given)")


def _tracker_arguments(p: argparse.ArgumentParser) -> None:
    """--tracker and what the trackers take, for `track` and `evaluate`."""
    from s3tracker.tracking import tracker_names

    p.add_argument("--tracker", default="s3", metavar="NAME", help=f"one of {', '.join(tracker_names())}")
    _checkpoint_arguments(p, "for the s3 trackers")
    p.add_argument("--device", choices=["cpu", "cuda"],
                   help="device for the s3 trackers and --stereo's learned disparity (default: cpu)")
    p.add_argument("--backend", choices=["torch", "onnxruntime"],
                   help="what runs the s3 trackers' networks: torch, or ONNX Runtime's CPU provider (pip install "
                        "-e '.[onnx]'; docs/onnx.md) (default: torch)")
    p.add_argument("--onnx", metavar="DIR", help="--backend onnxruntime: the graphs of `s3tracker export --onnx "
                                                 "DIR` (default: exported afresh into a temporary folder)")
    p.add_argument("--option", action="append", metavar="KEY=VALUE", help=OPTION_HELP)


def _tracker_options(args: argparse.Namespace) -> dict:
    """--checkpoint and --device, which only the model tracker takes (with --stereo, --device
    serves the learned disparity too), and every --option KEY=VALUE (`parse_options`; a key
    the tracker does not take is refused when it is made)."""
    from s3tracker.tracking import parse_options

    opts = {k: v for k in ("checkpoint", "fine_checkpoint", "visibility_checkpoint", "report_checkpoint", "device",
                           "backend", "onnx")
            if (v := getattr(args, k, None))}
    if getattr(args, "stereo", False) and not args.tracker.startswith("s3"):
        opts.pop("device", None)                 # the learned disparity's, `commands.stereo` passes it on
    if opts and not args.tracker.startswith("s3"):
        raise InputError(f"--{'/--'.join(opts).replace('_', '-')} applies to the s3 trackers only")
    return {**opts, **parse_options(getattr(args, "option", None) or [])}


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got '{text}'") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return value


def cmd_track(args: argparse.Namespace) -> int:
    from s3tracker.commands.queries import QuerySpec
    from s3tracker.commands.track import TrackRequest, run

    points = QuerySpec(args.queries, args.grid, args.mask, args.fov, args.fov_margin)
    return run(TrackRequest(args.video, points, args.tracker, _tracker_options(args), args.output, args.overlay,
                            args.jsonl, args.stereo, args.disparity, args.device, args.realtime, args.pace,
                            args.duration, args.frames, args.timeout, _source_options(args.source_option)))


def _source_options(pairs: list[str] | None) -> dict[str, str]:
    """--source-option KEY=VALUE, repeated -> {key: value} for the demuxer."""
    opts = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise InputError(f"--source-option {pair!r}: expected KEY=VALUE, e.g. rtsp_transport=tcp")
        opts[key] = value
    return opts


def cmd_evaluate(args: argparse.Namespace) -> int:
    from s3tracker.eval.evaluate import evaluate

    if args.disparity and not args.three_d:
        raise InputError("--disparity applies to --3d only")
    evaluate(args.dataset, args.tracker, args.json, tracker_options=_tracker_options(args),
             max_clips=args.max_clips, progress=sys.stderr.isatty(), three_d=args.three_d,
             disparity=args.disparity or "s3")
    return 0


def cmd_make_data(args: argparse.Namespace) -> int:
    from s3tracker.data.synthetic import make_dataset

    width, height = args.size
    seqs = make_dataset(args.out, clips=args.clips, frames=args.frames, width=width, height=height,
                        seed=args.seed, points=args.points, stereo=args.stereo)
    print(f"wrote {len(seqs)} clips under {args.out}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from s3tracker.train.run import kept_only_if_used
    from s3tracker.train.trainer import TrainOptions, train

    size = None
    if args.size:
        w, h = args.size
        size = (h, w)
    opts = TrainOptions(data=args.data, out=args.out, config=args.config, stage=args.stage, view=args.view,
                        highlights=args.highlights, instruments=args.instruments, init=args.init, steps=args.steps,
                        batch_size=args.batch_size, size=size, gap=args.gap, lr=args.lr, seed=args.seed,
                        checkpoint_every=args.checkpoint_every, val_every=args.val_every, val_clips=args.val_clips,
                        crop_bottom=args.crop_bottom, resume=args.resume, device=args.device or "auto",
                        progress=sys.stderr.isatty())
    with kept_only_if_used(args.out):
        path = train(opts)
    print(f"weights: {path}")
    return 0


def cmd_train_visibility(args: argparse.Namespace) -> int:
    from s3tracker.train.run import kept_only_if_used
    from s3tracker.train.visibility import train_visibility

    opts = VisibilityOptions(data=args.data, out=args.out, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                             patch_size=args.patch_size, size=(args.size[1], args.size[0]),
                             crop_bottom=args.crop_bottom, seed=args.seed, checkpoint_every=args.checkpoint_every,
                             val_every=args.val_every, val_clips=args.val_clips, threads=args.threads,
                             resume=args.resume, real_pairs=args.real_pairs, near=args.near, beside=args.beside,
                             on_instrument=args.on_instrument, init=args.init)
    with kept_only_if_used(args.out):
        path = train_visibility(opts)
    print(f"weights: {path}")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from s3tracker.serve import serve
    from s3tracker.tracking import check_tracker

    check_tracker(args.tracker)
    serve(args.host, args.port, args.root, args.tracker, {"device": args.device} if args.device else {},
          args.timeout)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from s3tracker.model.onnx_export import export_onnx

    manifest = export_onnx(args.onnx, checkpoint=args.checkpoint, fine_checkpoint=args.fine_checkpoint,
                           visibility_checkpoint=args.visibility_checkpoint, report_checkpoint=args.report_checkpoint)
    print(f"onnx: {args.onnx}  (encoder, pair, fine, visibility and report graphs, their configs, {manifest.name})")
    return 0


class _Parser(argparse.ArgumentParser):
    """Usage errors end like every bad input: one line on stderr, exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="s3tracker", description="Self-supervised point tracking for surgical video.")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("track", help="track query points through a video, a camera or a live stream",
                       formatter_class=_Defaults,
                       usage="%(prog)s SOURCE (--queries CSV | --grid N) (--output NPZ | --jsonl PATH) [options]")
    t.add_argument("video", metavar="SOURCE",
                   help="video file, folder of numbered frames or STIR sequence folder; or live: camera:N, "
                        "/dev/videoN, a stream URL (rtsp/rtmp/udp/tcp/srt/http(s)://...) or - (standard input)")
    q = t.add_mutually_exclusive_group(required=True)
    q.add_argument("--queries", help="CSV with header t,x,y (frame index, pixels) or JSON [[t,x,y],...]; on a "
                                     "live source t counts frames from the first one received")
    q.add_argument("--grid", type=_count(1), help="track an N x N grid of points starting at frame 0")
    t.add_argument("--output", metavar="NPZ", help="output .npz: tracks (T,N,2), visible (T,N), visible_prob "
                                                   "(T,N), queries, latency_ms, t (T,); required unless --jsonl")
    t.add_argument("--overlay", help="also write an .mp4 with the tracked points drawn")
    t.add_argument("--jsonl", metavar="PATH", help="one JSON line per frame as it is tracked (- = standard output): "
                                                   "t, pts_s, latency_ms, skipped, corrupt, points [[x,y,visible,prob]]")
    _tracker_arguments(t)
    t.add_argument("--stereo", action="store_true",
                   help="3-D tracking of a STIR sequence (with right/ and calib.json) or a SurgT case: the npz adds "
                        "points_3d (T,N,3) mm in the left camera frame (NaN: no valid disparity), tracks_right, "
                        "visible_right; --overlay shows both views")
    t.add_argument("--disparity", choices=["s3", "sgbm"],
                   help="--stereo: disparity stage, s3 (learned, default) or sgbm (OpenCV)")
    f = t.add_mutually_exclusive_group()
    f.add_argument("--mask", metavar="PNG", help="field-of-view mask (nonzero = tissue): --grid points start "
                                                 "inside it, points outside it count as hidden")
    f.add_argument("--fov", choices=["auto"], help="auto: find the field of view in the first frame (the "
                                                   "large bright region) and use it as --mask does")
    t.add_argument("--fov-margin", type=_count(0), metavar="PX",
                   help="--fov auto: grid points start this far inside the field of view (default 3%% of the "
                        "shorter side)")
    t.add_argument("--realtime", action="store_true", help="live: decode in a reader thread and track the newest "
                                                           "frame, skipping frames when the tracker falls behind")
    t.add_argument("--pace", action="store_true", help="deliver frames no faster than their timestamps "
                                                       "(replay a recording or a pipe as if live)")
    t.add_argument("--duration", type=_positive_seconds, metavar="S", help="stop S seconds after the first frame")
    t.add_argument("--frames", type=_count(1), metavar="N", help="stop after the source's first N frames")
    t.add_argument("--timeout", type=_positive_seconds, metavar="S",
                   help="live: give up opening, or end a stalled stream, after S s without a frame (default 10)")
    t.add_argument("--source-option", action="append", metavar="KEY=VALUE",
                   help="FFmpeg input option, repeatable (e.g. rtsp_transport=tcp, video_size=1280x1024)")
    t.set_defaults(func=cmd_track)

    e = sub.add_parser("evaluate", help="STIR protocol (and TAP-Vid where dense ground truth exists); "
                                        "SurgT cases by their keypoints", formatter_class=_Defaults)
    e.add_argument("dataset", help="folder holding STIR-layout clips (*/left*/seq*) or SurgT cases "
                                   "(calibration.yaml, gt_rectified_*.yaml)")
    e.add_argument("--json", required=True, help="output JSON; the STIRMetrics positions file is written beside it")
    _tracker_arguments(e)
    e.add_argument("--max-clips", type=_count(1), help="evaluate only the first N clips")
    e.add_argument("--3d", dest="three_d", action="store_true",
                   help="stereo: the STIR 3-D protocol (mm) too, needs right/ and calib.json, writes "
                        "OUT_positions3d.json; on SurgT cases, the 3-D error of the keypoints")
    e.add_argument("--disparity", choices=["s3", "sgbm"], help="--3d: disparity stage (default s3, the learned one)")
    e.set_defaults(func=cmd_evaluate)

    m = sub.add_parser("make-data", help="generate synthetic surgical clips with exact ground truth (STIR layout)",
                       formatter_class=_Defaults)
    m.add_argument("out", help="folder to write the clips into")
    m.add_argument("--clips", type=_count(1), default=8, help="clips to generate")
    m.add_argument("--frames", type=_count(1), default=48, help="frames per clip")
    m.add_argument("--size", type=parse_size, default=(1280, 1024), help="WxH (default 1280x1024)")
    m.add_argument("--seed", type=_count(0), default=1000, help=f"first seed; {seeds.RANGES}")
    m.add_argument("--points", type=_count(1), default=48, help="query points per clip")
    m.add_argument("--stereo", action="store_true", help="tissue with depth (40-120 mm), a rectified right camera, "
                                                         "STIR's calib.json and exact 3-D ground truth (mm)")
    m.set_defaults(func=cmd_make_data)

    r = sub.add_parser("train", help="self-supervised training by contrastive random walks", formatter_class=_Defaults)
    r.add_argument("--data", nargs="+", required=True, help="videos, frame folders, STIR or SurgT folders")
    r.add_argument("--out", required=True, help="run folder (checkpoints, logs, TensorBoard)")
    r.add_argument("--stage", default="coarse", choices=["coarse", "fine"],
                   help="coarse: the global matcher (default); fine: the local sub-pixel stage")
    r.add_argument("--config", default="small", choices=["small", "base"], help="coarse model size")
    r.add_argument("--view", type=_count(40), default=64, help="fine stage: side of the training views, samples")
    r.add_argument("--highlights", type=_probability, default=0.0,
                   help="fine stage: probability that each view a cycle returns through gets specular highlights of its own")
    r.add_argument("--instruments", type=_probability, default=0.0,
                   help="fine stage: probability that a cycle's views show a synthetic instrument that moves on its own")
    r.add_argument("--init", metavar="WEIGHTS", help="start from these weights (model.safetensors or a checkpoint of "
                                                     "the same stage): fine-tuning; ignored with --resume")
    r.add_argument("--steps", type=_count(1), default=2000, help="optimiser steps in all")
    r.add_argument("--batch-size", type=_count(1), default=8, help="clips (coarse) or views (fine) per step")
    r.add_argument("--size", type=parse_size, help="WxH the network sees (default: the config's; fine: 640x512)")
    r.add_argument("--gap", type=_count(1), default=2, help="largest frame gap k of the t -> t+k -> t cycles")
    r.add_argument("--lr", type=_learning_rate, default=4e-4, help="peak learning rate (AdamW, warm-up then cosine)")
    r.add_argument("--seed", type=_count(0), default=0, help="seed of every random draw (a run repeats exactly)")
    r.add_argument("--checkpoint-every", type=_count(1), default=100, help="steps between checkpoints")
    r.add_argument("--val-every", type=_count(0), default=250, help="steps between validations (0: never)")
    r.add_argument("--val-clips", type=_count(0), default=2, help=f"held-out synthetic clips (seeds {seeds.VALIDATION_START}+) to validate on")
    r.add_argument("--crop-bottom", type=_count(0), default=0, help="rows to drop at the bottom (a status bar)")
    r.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.safetensors")
    r.add_argument("--device", choices=["cpu", "cuda"], help="where to train (default: cuda when torch sees one)")
    r.set_defaults(func=cmd_train)

    d = VisibilityOptions(data=[], out="")
    v = sub.add_parser("train-visibility", formatter_class=_Defaults,
                       help="train the visibility classifier on unlabelled video (synthetic occluders)")
    v.add_argument("--data", nargs="+", required=True, help="videos, frame folders, STIR or SurgT folders")
    v.add_argument("--out", required=True, help="run folder (checkpoints, logs, TensorBoard)")
    v.add_argument("--steps", type=int, default=d.steps, help="optimiser steps in all")
    v.add_argument("--batch-size", type=int, default=d.batch_size, help="patch pairs per step")
    v.add_argument("--lr", type=float, default=d.lr, help="peak learning rate")
    v.add_argument("--patch-size", type=int, default=d.patch_size, help="patch side P, px (multiple of 8)")
    v.add_argument("--size", type=parse_size, default=(d.size[1], d.size[0]),
                   help=f"WxH working size frames are resized to (default {d.size[1]}x{d.size[0]})")
    v.add_argument("--crop-bottom", type=int, default=0, help="rows to drop at the bottom (a status bar)")
    v.add_argument("--seed", type=int, default=0, help="seed of every random draw (a run repeats exactly)")
    v.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every, help="steps between checkpoints")
    v.add_argument("--val-every", type=int, default=d.val_every, help="validate every N steps (0: never)")
    v.add_argument("--val-clips", type=int, default=d.val_clips,
                   help=f"held-out synthetic clips for validation (seeds {VAL_SEED}..)")
    v.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    v.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.safetensors")
    v.add_argument("--real-pairs", type=_probability, default=0.0, metavar="SHARE",
                   help="share of samples drawn from real correspondences the packaged tracker finds, cycle-"
                        "consistent, in the --data videos (train/real_pairs.py; default 0: none)")
    v.add_argument("--near", type=_probability, default=0.0, metavar="SHARE",
                   help="share of the wrong-match negatives taken on the tissue 0.5-1.5 patches from the point "
                        "(look-alikes; default 0: anywhere)")
    v.add_argument("--beside", type=_probability, default=0.0, metavar="SHARE",
                   help="share of the instrument negatives whose reference shows the same instrument beside the "
                        "point (it slid over it since; default 0)")
    v.add_argument("--on-instrument", type=_probability, default=0.0, metavar="SHARE",
                   help="share of the visible samples whose point lies on an instrument (the same instrument over "
                        "it in both patches; default 0)")
    v.add_argument("--init", metavar="WEIGHTS", help="start from these classifier weights (fine-tuning), e.g. "
                                                     "src/s3tracker/weights/visibility.safetensors")
    v.set_defaults(func=cmd_train_visibility)

    x = sub.add_parser("export", help="write the s3 tracker's networks as ONNX graphs, for ONNX Runtime "
                                      "(needs the onnx extra; docs/onnx.md)", formatter_class=_Defaults)
    x.add_argument("--onnx", required=True, metavar="DIR",
                   help="folder to write (an earlier export there is replaced): encoder, pair, fine and "
                        "visibility .onnx graphs, a .json config each, manifest.json with their sha256")
    _checkpoint_arguments(x, "to export")
    x.set_defaults(func=cmd_export)

    s = sub.add_parser("serve", help="a local web page: click points on a video or a live stream and watch "
                                     "them tracked (needs the serve extra)", formatter_class=_Defaults)
    s.add_argument("--host", default="127.0.0.1", help="address to listen on (only this machine by default)")
    s.add_argument("--port", type=_count(0), default=8000, help="port to listen on (0: any free one)")
    s.add_argument("--root", metavar="FOLDER", help="videos under this folder can be opened by path in the page "
                                                    "(default: uploads only)")
    s.add_argument("--tracker", default="s3", metavar="NAME", help="the page's default tracker")
    s.add_argument("--device", choices=["cpu", "cuda"], help="device for the s3 trackers (default: cpu)")
    s.add_argument("--timeout", type=_positive_seconds, default=10.0, metavar="S",
                   help="a live source that sends no frame for S s has stalled")
    s.set_defaults(func=cmd_serve)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    warnings.formatwarning = lambda msg, cat, *a, **k: f"s3tracker: warning: {msg}\n"
    try:
        return args.func(args)
    except InputError as exc:
        print(f"s3tracker: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("s3tracker: interrupted", file=sys.stderr)
        return 130
