"""The fine stage: shapes, the readout, the local cycle loss, sub-pixel matching, training resume."""

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import texture
from s3tracker.model.checkpoint import read_checkpoint
from s3tracker.model.fine import (FineConfig, FineMatcher, FineNet, sample_descriptors,
                                  window_readout)
from s3tracker.model.visibility import extract_patches
from s3tracker.errors import InputError
from s3tracker.tracking.s3 import DEFAULT_CHECKPOINT, DEFAULT_FINE, packaged as _packaged
from s3tracker.train.local_cycle import fine_batch, local_cycle_loss, local_logits, local_views, valid_nodes
from s3tracker.train.occlusions import add_highlights
from s3tracker.train.trainer import TrainOptions, train


def test_shapes_and_unit_descriptors():
    net = FineNet(FineConfig(channels=(8, 8, 8, 8, 8), dim=16))
    f = net(torch.rand(3, 3, 30, 34))
    assert f.shape == (3, 16, 30, 34)
    assert torch.allclose(f.norm(dim=1), torch.ones(3, 30, 34), atol=1e-5)
    assert sample_descriptors(f, torch.zeros(3, 2)).shape == (3, 16)


def test_windows_run_in_batches_give_the_features_of_one_call(monkeypatch):
    import s3tracker.model.fine as fine

    matcher = FineMatcher(FineNet(FineConfig(channels=(8, 8, 8, 8, 8), dim=16)))
    frame, centres = torch.rand(1, 3, 60, 80), torch.rand(11, 2) * torch.tensor([80.0, 60.0])
    monkeypatch.setattr(fine, "WINDOWS_PER_CALL", 3)                  # 11 windows in four calls
    batched = matcher.features(frame, centres, 4)
    monkeypatch.setattr(fine, "WINDOWS_PER_CALL", 1000)
    assert batched.shape == (11, 16, 9, 9)
    assert torch.allclose(batched, matcher.features(frame, centres, 4), atol=1e-6)
    assert matcher.features(frame, centres[:0], 4).shape == (0, 16, 9, 9)


def test_patches_are_centred_on_their_points():
    frame = torch.zeros(1, 3, 40, 50)
    frame[0, :, 17, 23] = 1.0
    p = extract_patches(frame, torch.tensor([[23.0, 17.0], [23.5, 17.0]]), 7, 1.0)
    assert p.shape == (2, 3, 7, 7)
    assert p[0, 0, 3, 3] == 1.0 and p[0, 0].sum() == 1.0
    assert torch.isclose(p[1, 0, 3, 3], torch.tensor(0.5)) and torch.isclose(p[1, 0, 3, 2], torch.tensor(0.5))


def test_readout_finds_a_peak_and_its_subsample_balance():
    fmap = torch.zeros(1, 2, 9, 9)
    fmap[0, 1] = -1.0
    fmap[0, :, 6, 2] = torch.tensor([1.0, 0.0])   # the match, at x offset -2, y offset +2
    desc = torch.tensor([[1.0, 0.0]])
    off, peak = window_readout(desc, fmap, torch.tensor(50.0))
    assert torch.allclose(off, torch.tensor([[-2.0, 2.0]]), atol=1e-3) and peak > 0.99
    fmap[0, :, 6, 3] = torch.tensor([1.0, 0.0])   # two equal neighbours: halfway
    off, _ = window_readout(desc, fmap, torch.tensor(50.0))
    assert torch.allclose(off, torch.tensor([[-1.5, 2.0]]), atol=1e-3)


def test_local_logits_match_a_direct_computation():
    g = torch.Generator().manual_seed(0)
    f0, f1 = torch.randn(2, 4, 9, 11, generator=g), torch.randn(2, 4, 9, 11, generator=g)
    r = 2
    out = local_logits(f0, f1, r)
    pad = F.pad(f1, (r,) * 4)
    for k, (dy, dx) in enumerate([(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]):
        ref = (f0 * pad[:, :, r + dy:r + dy + 9, r + dx:r + dx + 11]).sum(1)
        assert torch.allclose(out[:, k], ref, atol=1e-5), (dy, dx)
    box = local_logits(f0, f1, r, (2, 7, 3, 9))
    assert torch.allclose(box, out[..., 2:7, 3:9], atol=1e-5)


def test_local_cycle_loss_rewards_the_true_walk():
    """Codes that identify content: the walk that follows the known shifts comes home."""
    g = torch.Generator().manual_seed(1)
    codes = F.normalize(torch.randn(1, 16, 40, 40, generator=g), dim=1)
    f_t = codes[..., 5:35, 5:35]
    f_k = codes[..., 7:37, 4:34]          # content moved by (+1, -2) samples (x, y)
    b_t = codes[..., 5:35, 6:36]          # the backward view: content moved by (-1, 0)
    s = 30
    ys, xs = torch.meshgrid(torch.arange(s).float(), torch.arange(s).float(), indexing="ij")
    tau = torch.stack([xs - 1, ys])[None]
    valid = valid_nodes(tau, 3) | True
    valid[..., :4, :] = valid[..., -4:, :] = valid[..., :, :4] = valid[..., :, -4:] = False
    ce, readout, acc = local_cycle_loss(f_t, f_k, b_t, tau, valid, 3, torch.tensor(40.0))
    assert ce < 0.05 and readout < 0.05 and acc > 0.99
    wrong = tau.clone()
    wrong[:, 0] += 1                      # a target one sample off
    ce_w, readout_w, acc_w = local_cycle_loss(f_t, f_k, b_t, wrong, valid, 3, torch.tensor(40.0))
    assert ce_w > 5 and readout_w > 0.4 and acc_w < 0.01


def test_views_and_targets_agree():
    """tau is where each node of the forward view lies in the backward view."""
    img = torch.from_numpy(texture(200, 240, seed=3)).permute(2, 0, 1)[None].float() / 255
    vf_t, _, vb_t, tau, _ = local_views(img.expand(2, -1, -1, -1), img.expand(2, -1, -1, -1), 48,
                                        torch.Generator().manual_seed(0))
    norm = torch.stack([(2 * tau[:, 0] + 1) / 48 - 1, (2 * tau[:, 1] + 1) / 48 - 1], -1)
    back = F.grid_sample(vb_t, norm, align_corners=False)
    valid = valid_nodes(tau, 3)
    assert valid.any()
    err = (back - vf_t).abs().mean(1)[valid].mean()
    assert err < 0.25 * (vb_t - vf_t).abs().mean(1)[valid].mean()


def test_highlights_only_brighten_and_follow_their_probability():
    x = torch.rand(64, 3, 48, 48) * 0.8
    never = add_highlights(x, torch.Generator().manual_seed(0), 0.0)
    assert torch.equal(never, x)
    out = add_highlights(x, torch.Generator().manual_seed(0), 0.5)
    assert (out >= x).all() and out.max() <= 1.0
    lit = (out - x).flatten(1).amax(1) > 0.05
    assert 16 < int(lit.sum()) < 48                        # about half the images
    covered = ((out - x).mean(1) > 0.05).flatten(1).float().mean(1)[lit]
    assert float(covered.mean()) < 0.5                      # spots, not a white sheet


def test_fine_batch_pastes_highlights_into_the_return_views_only():
    img = torch.from_numpy(texture(200, 240, seed=3)).permute(2, 0, 1)[None].float().expand(4, -1, -1, -1) / 255
    plain = fine_batch(img, img, 48, 3, np.random.default_rng(0))
    lit = fine_batch(img, img, 48, 3, np.random.default_rng(0), highlights=1.0)
    assert torch.equal(plain[0], lit[0]) and torch.equal(plain[3], lit[3])       # vf_t and tau untouched
    assert (lit[1] >= plain[1]).all() and (lit[2] >= plain[2]).all()
    assert not torch.equal(lit[1], plain[1]) and not torch.equal(lit[2], plain[2])


def test_fine_batch_pastes_an_instrument_that_lies_on_frame_t_and_moves_on_its_own():
    """The instrument is where label warping says in vb_t (frame t twice) and elsewhere in vf_k."""
    img = torch.from_numpy(texture(200, 240, seed=3)).permute(2, 0, 1)[None].float().expand(8, -1, -1, -1) / 255
    plain = fine_batch(img, img, 48, 3, np.random.default_rng(0))
    with_ = fine_batch(img, img, 48, 3, np.random.default_rng(0), instruments=1.0)
    assert torch.equal(plain[3], with_[3])                                       # targets untouched
    vf_t, vf_k, vb_t, tau, valid = with_
    assert (plain[4] >= valid).all() and not torch.equal(plain[4], valid)   # tissue nodes it covers in vf_k left out
    changed = (vf_t - plain[0]).abs().mean(1) > 0.1                 # the instrument's pixels in vf_t
    assert 0.02 < float(changed.float().mean()) < 0.9
    norm = torch.stack([(2 * tau[:, 0] + 1) / 48 - 1, (2 * tau[:, 1] + 1) / 48 - 1], -1)
    home = F.grid_sample(vb_t, norm, align_corners=False)
    on = changed & valid
    err_home = (home - vf_t).abs().mean(1)[on].mean()
    err_k = (vf_k - vf_t).abs().mean(1)[on].mean()                  # vf_k: the same frame here, moved instrument
    assert err_home < 0.1 and err_k > 2 * err_home


@pytest.mark.skipif(not _packaged(DEFAULT_FINE).is_file(), reason="no packaged fine checkpoint")
def test_shipped_fine_stage_recovers_a_subpixel_shift():
    from s3tracker.model.fine import load_fine

    matcher = FineMatcher(load_fine(_packaged(DEFAULT_FINE)))
    img = texture(300, 400, seed=7)
    shift = 0.37
    moved = cv2.warpAffine(img, np.float32([[1, 0, shift], [0, 1, 0.0]]), (400, 300), flags=cv2.INTER_CUBIC)
    to = lambda a: torch.from_numpy(a).permute(2, 0, 1)[None].float() / 255
    step = matcher.step(400)
    xs, ys = np.meshgrid(np.linspace(100, 300, 5), np.linspace(90, 210, 4))
    pts = torch.from_numpy(np.stack([xs.ravel(), ys.ravel()], 1)).float()
    ref = matcher.reference(to(img), pts)
    guess = pts + torch.tensor([shift, 0.0]) + torch.tensor([1.5, -1.0]) * step
    xy, fb, _, _, _ = matcher.match([ref], to(moved), guess)
    err = (xy - pts - torch.tensor([shift, 0.0])).norm(dim=1)
    assert float(err.median()) < 0.1 and fb.median() < 0.5


def test_fine_training_resumes_step_for_step(moving_video, tmp_path):
    def opts(out, steps, **kw):
        return TrainOptions(data=[str(moving_video)], out=str(out), stage="fine", steps=steps, batch_size=2,
                            size=(80, 96), view=40, warmup=2, checkpoint_every=2, log_every=1, val_every=0,
                            progress=False, device="cpu", **kw)

    train(opts(tmp_path / "full", 4))
    train(opts(tmp_path / "split", 2))
    train(opts(tmp_path / "split", 4, resume=True))
    _, a, _, meta_a = read_checkpoint(tmp_path / "full" / "checkpoint.safetensors", kind="fine", config_type=FineConfig)
    _, b, _, meta_b = read_checkpoint(tmp_path / "split" / "checkpoint.safetensors", kind="fine", config_type=FineConfig)
    assert meta_a["step"] == meta_b["step"] == 4
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert '"loss_readout"' in (tmp_path / "full" / "log.jsonl").read_text()


def test_fine_training_starts_from_init_weights_and_refuses_foreign_ones(moving_video, tmp_path):
    def opts(out, **kw):
        return TrainOptions(data=[str(moving_video)], out=str(out), stage="fine", steps=1, batch_size=2,
                            size=(80, 96), view=40, warmup=1, lr=1e-9, checkpoint_every=1, log_every=1,
                            val_every=0, progress=False, device="cpu", highlights=0.5, **kw)

    init = _packaged(DEFAULT_FINE)
    if not init.is_file():
        pytest.skip("no packaged fine checkpoint")
    _, shipped, _, _ = read_checkpoint(init, kind="fine", config_type=FineConfig)
    _, tuned, _, _ = read_checkpoint(train(opts(tmp_path / "tuned", init=str(init))), kind="fine",
                                     config_type=FineConfig)
    assert all(torch.allclose(tuned[k], shipped[k], atol=1e-6) for k in shipped)   # lr 1e-9: hardly moved
    with pytest.raises(InputError, match="holds a 's3net' model, expected 'fine'"):
        train(opts(tmp_path / "foreign", init=str(_packaged(DEFAULT_CHECKPOINT))))
    assert not (tmp_path / "foreign").exists()


@pytest.mark.skipif(not _packaged(DEFAULT_FINE).is_file(), reason="no packaged fine checkpoint")
def test_one_read_and_recentred_read_find_a_clean_shift():
    """Both reads find the shift; without re-centring, the chain reference is cut from the
    first window around the match."""
    from s3tracker.model.fine import load_fine

    net = load_fine(_packaged(DEFAULT_FINE))
    img = torch.from_numpy(texture(240, 640, seed=2)).permute(2, 0, 1)[None].float() / 255   # 1 px per sample
    moved = torch.roll(img, shifts=(2, 3), dims=(2, 3))                # content moves by (+3, +2) px
    pts = torch.tensor([[200.0, 100.0], [400.0, 140.0]])
    for recentre in (True, False):
        m = FineMatcher(net, recentre=recentre)
        xy, fb, _, _, new = m.match([m.reference(img, pts)], moved, pts + 1.0)
        assert new.fmap.shape == (2, 32, 9, 9) and torch.allclose(new.xy, xy)
        assert (xy - pts - torch.tensor([3.0, 2.0])).norm(dim=1).max() < 0.5, recentre
        again, _, _, _, _ = m.match([new], moved, xy)         # the new reference is the moved point's
        assert (again - xy).norm(dim=1).max() < 1.0


def test_config_checks_are_the_shared_ones():
    from s3tracker.errors import InputError

    refused = {"dim must be an integer": {"name": "fine", "dim": 10**6},
               "channels must be an integer": {"name": "fine", "channels": [8, 8, "x", 8, 8]},
               "list of 5 integers": {"name": "fine", "channels": [8, 8]},
               "radius must be an integer": {"name": "fine", "radius": True},
               "must be a JSON object": [1],
               "unknown or missing keys": {"name": "fine", "depth": 3}}
    for message, config in refused.items():
        with pytest.raises(InputError, match=message):
            FineConfig.from_dict(config)
    assert FineConfig.from_dict(FineConfig().to_dict()) == FineConfig()
    net = FineNet(FineConfig(channels=(8, 8, 8, 8, 8), dim=16))
    assert net.config.approx_parameters() == sum(p.numel() for p in net.parameters())
