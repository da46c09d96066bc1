"""The visibility classifier: patches, synthetic occluder labels, the net, its trainer and CLI."""

import json

import cv2

import numpy as np
import pytest
import torch

from conftest import texture
from s3tracker.errors import InputError
from s3tracker.model.checkpoint import read_checkpoint, save_checkpoint
from s3tracker.model.config import get_config
from s3tracker.model.visibility import VisibilityConfig, VisibilityNet, extract_patches, load_visibility
from s3tracker.train.frames import FrameBank
from s3tracker.train.occlusions import KINDS, OcclusionMix, make_visibility_batch
from s3tracker.cli import build_parser
from s3tracker.train.visibility import VisibilityOptions, binary_scores, train_visibility

P = 16


@pytest.fixture(scope="module")
def bank() -> FrameBank:
    """Two tiny 'videos' of smooth texture drifting by a pixel a frame, frames 64x80."""
    clips = []
    for seed in (0, 1):
        big = texture(64, 100, seed)
        clips.append(np.stack([big[:, t:t + 80] for t in range(6)]))
    return FrameBank(clips)


def test_extract_patches_centres_on_the_point_and_is_black_outside():
    frame = torch.zeros(3, 40, 50)
    frame[:, 12, 30] = 1.0                                 # a bright pixel at x=30, y=12
    for shape in (frame, frame[None]):
        p = extract_patches(shape, torch.tensor([[30.0, 12.0], [31.0, 12.0]]), 8)
        assert p.shape == (2, 3, 8, 8)
        assert torch.allclose(p[0, :, 4, 4], torch.ones(3)) and abs(float(p[0].sum()) - 3) < 1e-4
        assert abs(float(p[1, 0, 4, 3]) - 1) < 1e-5        # the point 1 px to the right: bright pixel 1 px left
    half = extract_patches(frame, torch.tensor([[30.0, 12.0]]), 8, scale=2.0)
    assert abs(float(half[0, 0, 4, 4]) - 1) < 1e-5 and abs(float(half[0, 0, 4, 5])) < 1e-5
    white = torch.ones(3, 40, 50)
    out = extract_patches(white, torch.tensor([[-10.0, 20.0], [0.0, 0.0]]), 8)
    assert out[0].abs().sum() == 0.0                       # entirely outside: black
    assert out[1, :, 4:, 4:].min() > 1 - 1e-5 and out[1, :, :4, :].max() < 1e-5   # corner: black beyond the edges


def test_occluder_labels_match_the_centre_pixel(bank):
    rng = np.random.default_rng(0)
    b = make_visibility_batch(bank, 400, P, rng)
    c = P // 2
    assert b.ref.shape == b.cur.shape == (400, 3, P, P) and b.label.shape == (400,)
    assert 0.0 <= b.ref.min() and b.cur.max() <= 1.0
    kinds = {k: b.kind == i for i, k in enumerate(KINDS)}
    assert all(m.any() for m in kinds.values())
    assert torch.equal(b.label, (b.alpha[:, c, c] <= 0.5).float())          # label <-> centre covered
    assert (b.label[kinds["clean"]] == 1).all() and (b.label[kinds["wrong"]] == 0).all()
    for k in ("instrument", "smoke", "glare", "border"):                     # both classes
        assert 0 < b.label[kinds[k]].mean() < 1, k
    bd = kinds["border"]
    assert (b.cur[bd & (b.label == 0)][:, :, c, c] == 0).all()              # outside the frame: black centre
    # an instrument or dense smoke really covers the centre: the centre pixel changes
    occ = (kinds["instrument"] | kinds["smoke"]) & (b.label == 0)
    assert (b.alpha[occ][:, c, c] > 0.5).all()
    # a batch depends on the generator only
    again = make_visibility_batch(bank, 400, P, np.random.default_rng(0))
    assert torch.equal(again.cur, b.cur) and torch.equal(again.label, b.label)
    with pytest.raises(ValueError):
        OcclusionMix(clean=-1).probabilities()


def test_net_shape_and_probability():
    net = VisibilityNet(VisibilityConfig(patch_size=P, channels=(4, 8, 8, 8), hidden=8)).eval()
    assert net.patch_size == P
    ref, cur = torch.rand(5, 3, P, P), torch.rand(5, 3, P, P)
    assert net(ref, cur).shape == (5,)
    prob = net.probability(ref, cur, chunk=2)
    assert prob.shape == (5,) and ((0 <= prob) & (prob <= 1)).all()
    with pytest.raises(ValueError):
        net(ref, cur[:, :, :8])



def test_inference_copy_folds_the_batch_norms_and_gives_the_same_probabilities():
    torch.manual_seed(0)
    net = VisibilityNet(VisibilityConfig(patch_size=P, channels=(4, 8, 8, 8), hidden=8))
    for m in net.modules():                       # running statistics and affine parameters away from 0 / 1
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5), m.bias.data.uniform_(-0.2, 0.2)
    net.eval()
    fast = net.for_inference()
    ref, cur = torch.rand(6, 3, P, P), torch.rand(6, 3, P, P)
    assert torch.allclose(fast(ref, cur), net(ref, cur), atol=1e-5)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())      # the network itself is left as it was

def test_binary_scores():
    s = binary_scores(torch.tensor([1.0, -1.0, 1.0, 1.0]), torch.tensor([1.0, 0.0, 0.0, 1.0]))
    assert s["accuracy"] == 0.75 and s["visible_recall"] == 1.0 and s["occluded_recall"] == 0.5
    assert s["balanced_accuracy"] == 0.75


def _opts(tmp_path, name: str, steps: int, **kw) -> VisibilityOptions:
    kw = {"warmup": 2, "size": (64, 80), **kw}
    return VisibilityOptions(data=[], out=str(tmp_path / name), steps=steps, batch_size=32, patch_size=P,
                             checkpoint_every=5, log_every=5, val_every=0, threads=1, progress=False, **kw)


def _train(bank, opts, monkeypatch):
    monkeypatch.setattr(FrameBank, "load", classmethod(lambda cls, *a, **k: bank))
    return train_visibility(opts)


@pytest.mark.slow
def test_training_reduces_the_loss(bank, tmp_path, monkeypatch):
    torch.manual_seed(0)
    path = _train(bank, _opts(tmp_path, "run", 40, lr=3e-3), monkeypatch)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert len(log) == 8
    assert np.mean([r["loss"] for r in log[-2:]]) < log[0]["loss"]
    assert (tmp_path / "run" / "training_curves.png").stat().st_size > 0
    assert any((tmp_path / "run" / "tb").iterdir())
    net = load_visibility(path)
    assert not net.training and net.patch_size == P


@pytest.mark.slow
def test_resume_continues_from_the_saved_step(bank, tmp_path, monkeypatch):
    # (the learning rate depends on the step count after the warm-up: stop within it)
    _train(bank, _opts(tmp_path, "full", 10, warmup=5), monkeypatch)
    _train(bank, _opts(tmp_path, "split", 5, warmup=5), monkeypatch)
    _train(bank, _opts(tmp_path, "split", 10, warmup=5, resume=True), monkeypatch)
    _, a, _, meta_a = read_checkpoint(tmp_path / "full" / "checkpoint.safetensors", "visibility", VisibilityConfig)
    _, b, extra, meta_b = read_checkpoint(tmp_path / "split" / "checkpoint.safetensors", "visibility",
                                          VisibilityConfig)
    assert meta_a["step"] == meta_b["step"] == 10 and any(k.startswith("optim.") for k in extra)
    steps = [json.loads(line)["step"] for line in (tmp_path / "split" / "log.jsonl").read_text().splitlines()]
    assert steps == [5, 10]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    with pytest.raises(InputError, match="this run asks for"):
        _train(bank, _opts(tmp_path, "split", 12, resume=True, size=(64, 96)), monkeypatch)


def test_checkpoint_round_trip_and_refusals(tmp_path):
    cfg = VisibilityConfig(patch_size=P, channels=(4, 8, 8, 8), hidden=8, image_size=(64, 80))
    net = VisibilityNet(cfg).eval()
    save_checkpoint(tmp_path / "v.safetensors", cfg, net.state_dict(), kind="visibility")
    back = load_visibility(tmp_path / "v.safetensors")
    ref, cur = torch.rand(3, 3, P, P), torch.rand(3, 3, P, P)
    assert back.config == cfg and torch.equal(back(ref, cur), net(ref, cur))
    save_checkpoint(tmp_path / "s3.safetensors", get_config("small"), {"w": torch.zeros(1)})
    with pytest.raises(InputError, match="expected 'visibility'"):
        load_visibility(tmp_path / "s3.safetensors")
    other = VisibilityConfig(patch_size=P, channels=(4, 8, 8, 16), hidden=8)
    save_checkpoint(tmp_path / "bad.safetensors", other, net.state_dict(), kind="visibility")
    with pytest.raises(InputError, match="does not fit"):
        load_visibility(tmp_path / "bad.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint")
    for name in ("junk.safetensors", "missing.safetensors"):
        with pytest.raises(InputError):
            load_visibility(tmp_path / name)


def test_cli_turns_bad_inputs_into_input_errors(tmp_path, moving_video):
    parser = build_parser()
    base = ["train-visibility", "--out", str(tmp_path / "r"), "--val-every", "0", "--size", "80x64",
            "--patch-size", "16", "--batch-size", "4", "--threads", "1"]
    for extra, message in ((["--data", str(tmp_path / "none.mp4")], "no such training data"),
                           (["--data", str(moving_video), "--steps", "0"], "--steps"),
                           (["--data", str(moving_video), "--patch-size", "12"], "--patch-size"),
                           (["--data", str(moving_video), "--val-clips", "60"], "--val-clips")):
        args = parser.parse_args(base + extra)
        with pytest.raises(InputError, match=message):
            args.func(args)
    args = parser.parse_args(base + ["--data", str(moving_video), "--steps", "2"])
    assert args.func(args) == 0 and (tmp_path / "r" / "visibility.safetensors").is_file()


@pytest.mark.parametrize("config, message", [
    ({"name": "v", "hidden": 10**9}, "hidden must be an integer"),
    ({"name": "v", "channels": [4096] * 4, "patch_size": 1024}, "parameters, more than"),
    ({"name": "v", "patch_size": 12}, "multiple of 8"),
    ({"name": "v", "channels": [1, 2, "x", 4]}, "channels must be an integer"),
    ({"name": "v", "hidden": True}, "hidden must be an integer"),
    ([1], "must be a JSON object"),
    ({"name": "v", "depth": 3}, "unknown or missing keys")])
def test_config_checks_are_modelconfigs(config, message):
    with pytest.raises(InputError, match=message):
        VisibilityConfig.from_dict(config)
    assert VisibilityConfig.from_dict(VisibilityConfig().to_dict()) == VisibilityConfig()


def test_tracker_patches_centre_on_the_point_whatever_the_videos_aspect():
    """The working-size image is the frame resized to the classifier's size, so a 16:9 video
    scales x and y apart: a point's patch must be centred on its own pixel (it was read at y
    scaled like x, up to 57 working px away on a 960x540 video)."""
    from s3tracker.tracking.s3.groups import VisibilityOptions as Check
    from s3tracker.tracking.s3.verify import Looks

    net = VisibilityNet(VisibilityConfig(patch_size=8, image_size=(64, 80)))
    looks = Looks(net, Check(), 1)
    for width, height in ((240, 135), (160, 124), (80, 64)):
        x, y = int(0.7 * width), int(0.8 * height)
        yy, xx = np.mgrid[:height, :width]
        blob = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * (0.04 * width) ** 2))   # a bright blob on the point
        frame = np.repeat((255 * blob).astype(np.uint8)[:, :, None], 3, 2)
        small = cv2.resize(frame, (80, 64), interpolation=cv2.INTER_AREA)
        image = torch.from_numpy(small).permute(2, 0, 1)[None].float() / 255
        patch = looks.patches(image, np.float32([[x, y]]), (width, height))[0, 0]
        assert np.unravel_index(int(patch.argmax()), patch.shape) == (4, 4), (width, height)


def test_near_and_beside_negatives():
    """`near` puts a share of the wrong samples 0.5-1.5 patches from the point; `beside`
    shows an instrument sample's occluder beside the point in `ref`; a mix without them
    draws the batches it drew before."""
    bank = FrameBank([np.stack([texture(128, 160, s)] * 4) for s in (0, 1)])
    base = make_visibility_batch(bank, 64, P, np.random.default_rng(3))
    again = make_visibility_batch(bank, 64, P, np.random.default_rng(3), OcclusionMix(near=0.0, beside=0.0))
    assert torch.equal(base.cur, again.cur) and torch.equal(base.ref, again.ref)
    mix = OcclusionMix(clean=0, instrument=1, smoke=0, glare=0, border=0, wrong=1, near=1.0, beside=1.0, same_frame=1.0)
    b = make_visibility_batch(bank, 200, P, np.random.default_rng(4), mix)
    wrong, inst = b.kind == KINDS.index("wrong"), b.kind == KINDS.index("instrument")
    assert (b.label[wrong] == 0).all() and wrong.any() and inst.any()
    plain = make_visibility_batch(bank, 200, P, np.random.default_rng(4),
                                  OcclusionMix(clean=0, instrument=1, smoke=0, glare=0, border=0, wrong=1, same_frame=1.0))
    # the instrument's colour shows up in ref: ref differs from the plain batch's on instrument samples
    assert (b.ref[inst] - plain.ref[inst]).abs().amax(dim=(1, 2, 3)).gt(0.05).float().mean() > 0.5


def test_points_on_an_instrument_are_visible_samples_with_it_in_both_patches():
    """`on`: a share of the clean samples show the same instrument over the centre of ref
    and cur, labelled visible; a mix without them draws the batches it drew before."""
    bank = FrameBank([np.stack([texture(128, 160, s)] * 4) for s in (0, 1)])
    base = make_visibility_batch(bank, 64, P, np.random.default_rng(3))
    again = make_visibility_batch(bank, 64, P, np.random.default_rng(3), OcclusionMix(on=0.0))
    assert torch.equal(base.cur, again.cur) and torch.equal(base.ref, again.ref)
    red = np.zeros((4, 128, 160, 3), np.uint8)
    red[..., 0] = 200                                  # tissue with no green: a grey instrument shows
    clean = dict(clean=1, instrument=0, smoke=0, glare=0, border=0, wrong=0)
    c = P // 2

    def grey_centre(x: torch.Tensor) -> torch.Tensor:
        return x[:, 1, c, c] > 0.5 * x[:, 0, c, c]

    on = make_visibility_batch(FrameBank([red]), 200, P, np.random.default_rng(4), OcclusionMix(**clean, on=1.0))
    plain = make_visibility_batch(FrameBank([red]), 200, P, np.random.default_rng(4), OcclusionMix(**clean))
    assert (on.label == 1).all() and (on.alpha == 0).all()
    assert (grey_centre(on.ref) & grey_centre(on.cur)).float().mean() > 0.4
    assert (grey_centre(plain.ref) & grey_centre(plain.cur)).float().mean() < 0.1


@pytest.mark.parametrize("name", ["real_pairs", "near", "beside", "on_instrument"])
def test_sample_shares_must_be_shares(name, tmp_path):
    with pytest.raises(InputError, match=f"--{name.replace('_', '-')} must be a share"):
        VisibilityOptions(data=[str(tmp_path)], out=str(tmp_path / "run"), **{name: 1.5}).check()
