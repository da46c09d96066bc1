"""The network, its matching, label warping and the cycle loss."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from s3tracker.errors import InputError
from s3tracker.model import CONFIGS, S3Net
from s3tracker.model.checkpoint import load_model, read_checkpoint, save_checkpoint
from s3tracker.model.config import ModelConfig
from s3tracker.model.encoder import instance_norm
from s3tracker.model.matching import affinity_logits, flow_at, transition, windowed_soft_argmax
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
    assert transition(g0, g1).shape == (2, e.shape[2] * e.shape[3], e.shape[2] * e.shape[3])


def test_transition_rows_say_where_each_location_moves():
    torch.manual_seed(0)
    h, w, d = 5, 6, 32
    f0 = 2 * torch.randn(1, d, h, w)
    f1 = torch.roll(f0, shifts=1, dims=3)                 # frame 1: everything one node to the right
    a = transition(f0, f1)
    rows, cols = f0.flatten(2)[0].T, f1.flatten(2)[0].T   # (HW, d): location i's feature
    assert torch.allclose(a[0], (rows @ cols.T / math.sqrt(d)).softmax(dim=1), atol=1e-6)
    i = torch.arange(h * w)
    assert torch.equal(a[0].argmax(dim=1), i // w * w + (i % w + 1) % w)     # row i peaks where i went


def test_position_encoding_halves():
    pos = sine_position(16, 4, 6)
    assert pos.shape == (1, 16, 4, 6)
    assert torch.allclose(pos[0, :8, :, 0], pos[0, :8, :, 5])      # y half constant along x
    assert torch.allclose(pos[0, 8:, 0, :], pos[0, 8:, 3, :])      # x half constant along y


def _window_mask(h: int, w: int, windows: int, shift: bool) -> torch.Tensor:
    """(HW, HW) bool: the tokens each token may attend to, stated in the map's own coordinates:
    the same window of a windows x windows grid, moved by half a window when `shift`, with
    the windows cut at the map's edges (no wrap-around)."""
    wh, ww = h // windows, w // windows
    sh, sw = (wh // 2, ww // 2) if shift else (0, 0)
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    wy, wx = torch.div(ys - sh, wh, rounding_mode="floor"), torch.div(xs - sw, ww, rounding_mode="floor")
    ids = ((wy + 1) * (windows + 2) + wx + 1).flatten()
    return ids[:, None] == ids[None, :]


def _masked_global(layer, x: torch.Tensor, source: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """AttentionLayer's computation as global attention under an explicit mask."""
    q, k, v = layer.q(x), layer.k(source), layer.v(source)
    logits = q @ k.transpose(1, 2) / math.sqrt(x.shape[-1])
    msg = layer.norm1(layer.merge(logits.masked_fill(~allowed, float("-inf")).softmax(dim=-1) @ v))
    if layer.ffn is not None:
        msg = layer.norm2(layer.ffn(torch.cat([x, msg], dim=-1)))
    return x + msg


@pytest.mark.parametrize("h, w, windows", [(8, 8, 2), (12, 8, 2), (16, 16, 4)])
def test_windowed_attention_is_global_attention_masked_to_shifted_windows(h, w, windows):
    torch.manual_seed(0)
    t = PairTransformer(16, 3, windows=windows, ffn_expansion=1)
    f0, f1 = torch.randn(2, 16, h, w), torch.randn(2, 16, h, w)
    with torch.no_grad():
        out0, out1 = t(f0, f1)
        x = torch.cat([f0, f1]).flatten(2).transpose(1, 2)                 # (2B, HW, C)
        for i, block in enumerate(t.blocks):                               # shifted on odd blocks
            allowed = _window_mask(h, w, windows, shift=i % 2 == 1)
            other = torch.cat([x[2:], x[:2]])                              # the other frame, as the block got it
            x = _masked_global(block.cross_attn, _masked_global(block.self_attn, x, x, allowed), other, allowed)
    ref = x.transpose(1, 2).reshape(4, 16, h, w)
    assert torch.allclose(out0, ref[:2], atol=1e-5) and torch.allclose(out1, ref[2:], atol=1e-5)



def test_shifted_windows_run_under_bf16_autocast():
    torch.manual_seed(0)
    t = PairTransformer(16, 2, windows=2, ffn_expansion=1)
    f0, f1 = torch.randn(1, 16, 8, 8), torch.randn(1, 16, 8, 8)
    with torch.no_grad():
        ref, _ = t(f0, f1)
        with torch.autocast("cpu", dtype=torch.bfloat16):          # the shift mask follows the query's dtype
            low, _ = t(f0, f1)
    assert torch.allclose(low.float(), ref, atol=0.1)


def test_encoder_norm_is_instance_norm():
    x = torch.randn(2, 6, 9, 11) * 3 + 1
    assert torch.allclose(instance_norm(6)(x), F.instance_norm(x), atol=1e-5)
    assert not list(instance_norm(6).parameters()) and not list(instance_norm(6).buffers())

def test_windowed_soft_argmax_reads_the_peak():
    h, w = 6, 7
    logits = torch.full((1, 1, h * w), -50.0)
    logits[0, 0, 3 * w + 4] = 10.0                                  # node (x=4, y=3)
    logits[0, 0, 0] = 9.9                                           # far away: outside the window
    xy = windowed_soft_argmax(logits, h, w, radius=1)
    assert torch.allclose(xy[0, 0], torch.tensor([4.0, 3.0]), atol=1e-3)


def test_sparse_flow_at_nodes_and_between_them_matches_the_dense_readout():
    torch.manual_seed(0)
    h, w, width, height = 5, 6, 60, 40                        # 10 px per node across, 8 down
    g0, g1 = torch.randn(1, 8, h, w), torch.randn(1, 8, h, w)
    target = windowed_soft_argmax(affinity_logits(g0, g1) * 0.5, h, w, radius=1)[0]      # (hw, 2) grid
    ys, xs = np.mgrid[0:h, 0:w]
    dense = (target.numpy() - np.stack([xs.ravel(), ys.ravel()], 1)) * [width / w, height / h]   # px
    centres = np.stack([(xs.ravel() + 0.5) * width / w - 0.5, (ys.ravel() + 0.5) * height / h - 0.5], 1)
    sparse = flow_at(g0, g1, centres.astype(np.float32), width, height, logit_scale=0.5, radius=1)
    np.testing.assert_allclose(sparse, dense, atol=1e-4)       # on a node: that node's own flow
    half = centres[[0]] + [width / w / 2, 0]                   # halfway between nodes 0 and 1
    mid = flow_at(g0, g1, half.astype(np.float32), width, height, logit_scale=0.5, radius=1)
    np.testing.assert_allclose(mid[0], (dense[0] + dense[1]) / 2, atol=1e-4)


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
