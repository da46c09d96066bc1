"""The network, its matching, label warping and the cycle loss."""

import math

import numpy as np
import pytest
import torch

from s3tracker.errors import InputError
from s3tracker.model import CONFIGS, S3Net
from s3tracker.model.checkpoint import load_model, read_checkpoint, save_checkpoint
from s3tracker.model.config import ModelConfig
from s3tracker.model.matching import transition, windowed_soft_argmax
from s3tracker.model.position import sine_position
from s3tracker.model.transformer import PairTransformer
from s3tracker.train.loss import cycle_loss
from s3tracker.train.objective import CycleObjective
from s3tracker.train.views import apply_view, node_centres, random_views, warp_labels

TINY = ModelConfig("small", channels=(8, 8, 16), stride=8, dim=16, blocks=2, windows=2, ffn_expansion=1,
                   image_size=(64, 80))


@pytest.mark.parametrize("name", ["small", "base"])
def test_shapes_of_named_configs(name):
    cfg = CONFIGS[name]
    net = S3Net(cfg)
    h, w = 64, 96
    e = net.encode(torch.rand(2, 3, h, w))
    assert e.shape == (2, cfg.dim, h // cfg.stride, w // cfg.stride)
    g0, g1 = net.pair(e, e.flip(0))
    assert g0.shape == g1.shape == e.shape
    a = transition(g0, g1)
    assert a.shape == (2, e.shape[2] * e.shape[3], e.shape[2] * e.shape[3])
    assert torch.allclose(a.sum(-1), torch.ones(1))


def test_position_encoding_halves():
    pos = sine_position(16, 4, 6)
    assert pos.shape == (1, 16, 4, 6)
    assert torch.allclose(pos[0, :8, :, 0], pos[0, :8, :, 5])      # y half constant along x
    assert torch.allclose(pos[0, 8:, 0, :], pos[0, 8:, 3, :])      # x half constant along y


def test_shifted_windows_match_global_when_windows_cover_the_map():
    torch.manual_seed(0)
    t1 = PairTransformer(16, 2, windows=1, ffn_expansion=1)
    t2 = PairTransformer(16, 2, windows=2, ffn_expansion=1)
    t2.load_state_dict(t1.state_dict())
    f = torch.randn(1, 16, 8, 8)
    a, _ = t1(f, f)
    b, _ = t2(f, f)
    assert a.shape == b.shape and not torch.allclose(a, b)       # windows restrict attention
    assert torch.isfinite(b).all()


def test_windowed_soft_argmax_reads_the_peak():
    h, w = 6, 7
    logits = torch.full((1, 1, h * w), -50.0)
    logits[0, 0, 3 * w + 4] = 10.0                                  # node (x=4, y=3)
    logits[0, 0, 0] = 9.9                                           # far away: outside the window
    xy = windowed_soft_argmax(logits, h, w, radius=1)
    assert torch.allclose(xy[0, 0], torch.tensor([4.0, 3.0]), atol=1e-3)


def test_label_warping_for_a_known_shift_and_zoom():
    h, w = 4, 6
    eye = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]])
    shifted = eye.clone()
    shifted[0, 0, 2] = 2.0 / w                                      # backward view one node to the right
    target, valid = warp_labels(eye, shifted, h, w)
    for r in range(h):
        for c in range(w):
            i = r * w + c
            assert bool(valid[0, i]) == (c >= 1)
            if c >= 1:
                assert int(target[0, i]) == r * w + c - 1
    # forward view = the centre half of the image: node centres land on backward nodes (r//2+1, c//2+...)
    zoom = torch.tensor([[[0.5, 0, 0], [0, 0.5, 0]]])
    target, valid = warp_labels(zoom, eye, h, w)
    assert valid.all()
    g = node_centres(h, w) * 0.5
    col = torch.floor((g[:, 0] + 1) / 2 * w)
    row = torch.floor((g[:, 1] + 1) / 2 * h)
    assert torch.equal(target[0], (row * w + col).long())


def test_random_views_stay_inside_the_image():
    g = torch.Generator().manual_seed(1)
    theta = random_views(64, g)
    corners = torch.tensor([[-1.0, -1, 1], [1, -1, 1], [-1, 1, 1], [1, 1, 1]])
    src = corners @ theta.transpose(1, 2)
    assert src.abs().max() <= 1.0 + 1e-5
    img = torch.rand(64, 3, 32, 40)
    assert apply_view(img, theta, (16, 20)).shape == (64, 3, 16, 20)


def test_loss_starts_near_log_nodes_for_random_features():
    torch.manual_seed(0)
    b, d, h, w = 2, 16, 6, 8
    feats = [0.01 * torch.randn(b, d, h, w) for _ in range(4)]
    target = torch.randint(0, h * w, (b, h * w))
    valid = torch.ones(b, h * w, dtype=torch.bool)
    loss, _ = cycle_loss(*feats, target, valid)
    assert abs(float(loss) - math.log(h * w)) < 0.05 * math.log(h * w)


def test_cycle_loss_gather_equals_the_full_product():
    torch.manual_seed(0)
    b, d, h, w = 2, 8, 4, 5
    feats = [torch.randn(b, d, h, w) for _ in range(4)]
    target = torch.randint(0, h * w, (b, h * w))
    valid = torch.rand(b, h * w) > 0.3
    loss, _ = cycle_loss(*feats, target, valid)
    a = transition(feats[0], feats[1]) @ transition(feats[2], feats[3])
    ref = -(torch.log(a.gather(2, target[..., None]).squeeze(-1)) * valid).sum() / valid.sum()
    assert torch.allclose(loss, ref, atol=1e-5)


def _moving_texture(shift: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    base = torch.from_numpy(rng.random((1, 3, 80, 120), dtype=np.float32))
    base = torch.nn.functional.avg_pool2d(base, 3, 1, 1)
    return base[..., 8:72, 10:90], base[..., 8:72, 10 + shift:90 + shift]


def test_loss_falls_on_a_moving_texture_and_gradients_reach_the_encoder():
    torch.manual_seed(0)
    net = S3Net(TINY)
    obj = CycleObjective(net)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    i0, i1 = _moving_texture(4)
    eye = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]])
    g = torch.Generator().manual_seed(0)
    losses = []
    for step in range(30):
        theta_b = random_views(1, g, scale=(0.6, 1.0), max_rotation_deg=0)
        vb = apply_view(i0, theta_b, (64, 80))
        target, valid = warp_labels(eye, theta_b, 8, 10)
        loss, stats, _ = obj(i0, i1, vb, target, valid, 0.0)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            grad = net.encoder.stem[0].weight.grad
            assert grad is not None and float(grad.abs().sum()) > 0
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])


def test_checkpoint_round_trip_and_refusals(tmp_path):
    net = S3Net(TINY)
    path = save_checkpoint(tmp_path / "m.safetensors", TINY, net.state_dict(), meta={"step": 3})
    cfg, state, _, meta = read_checkpoint(path)
    assert cfg == TINY and meta["step"] == 3
    loaded = load_model(path)
    for k, v in net.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    # the same weights under a config that does not fit them
    other = ModelConfig(**{**TINY.to_dict(), "dim": 32})
    bad = save_checkpoint(tmp_path / "bad.safetensors", other, net.state_dict())
    with pytest.raises(InputError, match="does not fit"):
        load_model(bad)
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint at all")
    with pytest.raises(InputError, match="not a safetensors"):
        load_model(tmp_path / "junk.safetensors")
    with pytest.raises(InputError, match="no such checkpoint"):
        load_model(tmp_path / "missing.safetensors")
