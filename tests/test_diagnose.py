"""benchmarks/diagnose.py's measurements on one tiny validation clip: finite and in range."""

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from s3tracker.model.checkpoint import load_model

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "diagnose.py"


@pytest.fixture(scope="module")
def diag():
    spec = importlib.util.spec_from_file_location("diagnose_under_test", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module          # dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def setup(diag):
    torch.set_num_threads(1)
    model = load_model(diag.default_checkpoint())
    clip = diag.prepare_clip(model, 900, frames=4, width=160, height=128, points=8)
    return model, clip


def _share(x) -> bool:
    return 0.0 <= float(np.mean(x)) <= 1.0


def test_grid_helpers(diag):
    gxy = diag.grid_coords(np.array([[0.0, 0.0], [639.0, 511.0]]), 640, 512, 40, 32)
    assert np.allclose(gxy, [[-15 / 32, -15 / 32], [39 + 15 / 32, 31 + 15 / 32]])
    assert list(diag.nearest_node(gxy, 40, 32)) == [0, 40 * 32 - 1]
    assert diag.in_grid(gxy, 40, 32).all() and not diag.in_grid(np.array([[40.0, 0.0]]), 40, 32).any()


def test_local_soft_argmax_matches_library(diag):
    from s3tracker.model.matching import windowed_soft_argmax

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(50, 6 * 7, generator=g) * 3
    for radius in (1, 2, 3):
        for scale in (0.5, 2.0):
            ours = diag.local_soft_argmax(logits, 6, 7, radius, scale)
            ref = windowed_soft_argmax(logits[None] * scale, 6, 7, radius)[0]
            assert torch.allclose(ours, ref, atol=1e-5)


def test_refuses_evaluation_seeds(diag, setup):
    with pytest.raises(ValueError):
        diag.prepare_clip(setup[0], 1000, frames=2, width=64, height=64, points=2)


def test_measurements_in_range(diag, setup):
    model, clip = setup
    h, w = clip.feats.shape[-2:]
    direct = diag.direct_eval(model, clip, [1, 3], with_pos=True)
    no_pos = diag.direct_eval(model, clip, [3], with_pos=False)
    for stats in (direct[1], direct[3], no_pos[3]):
        for key in ("correct", "within1", "zero_correct", "identity", "row_identity"):
            assert _share(stats[key]), key
        assert np.all((stats["peak"] > 0) & (stats["peak"] <= 1 + 1e-6))
        assert np.all((stats["entropy"] >= -1e-6) & (stats["entropy"] <= math.log(h * w) + 1e-4))
        assert np.isfinite(stats["epe"]).all() and np.isfinite(stats["disp"]).all()
        assert (stats["within1"] >= stats["correct"]).all()

    ps = diag.position_share(model, [clip], [1])
    assert all(np.isfinite(v) for v in ps.values())
    assert math.isclose(ps["pos_norm"], math.sqrt(model.config.dim / 2), rel_tol=1e-4)
    for key in ("input_pp_r2", "output_pos_r2", "output_pos_argmax", "posonly_identity"):
        assert 0 <= ps[key] <= 1 + 1e-6, key

    readouts = [("argmax", "argmax", None, 1.0), ("soft r=2 x1", "soft", 2, 1.0), ("global", "soft", None, 0.5)]
    cons = diag.consecutive_eval(model, clip, readouts)
    for name, *_ in readouts:
        r = cons[name]
        assert len(r["err"]) > 0 and np.isfinite(r["err"]).all() and np.isfinite(r["end"]).all()
        assert (r["pred"] >= 0).all() and np.allclose(r["gt"] ** 2, r["gt2"], atol=1e-6)
    # the 4-corner read-out used for chaining agrees with the tracker-style point_flow
    g0, g1 = (x[0] for x in model.pair(clip.feats[:1] + diag.positions(model, h, w),
                                       clip.feats[1:2] + diag.positions(model, h, w)))
    flow = diag.point_flow(g0, g1, clip.tracks[0], "soft", 2, 1.0)
    assert flow.shape == (clip.tracks.shape[1], 2) and np.isfinite(flow).all()

    offs = diag.offset_eval(model, clip, [0])
    for stats in offs.values():
        assert _share(stats["correct"]) and np.isfinite(stats["epe"]).all()
    assert offs[(0, "offset")]["identity"].mean() <= offs[(0, "aligned")]["identity"].mean()

    tv = diag.training_views_eval(model, [clip], batches=1, batch=1)
    for key in ("cycle_acc", "backward_acc", "forward_identity", "fwd_zero_acc", "fwd_model_acc"):
        assert 0 <= tv[key] <= 1, key


def test_tables(diag):
    text = diag.md_table(["a", "b"], [[1, 0.5], [2, float("nan")]])
    assert text.splitlines() == ["| a | b |", "|---|---|", "| 1 | 0.500 |", "| 2 | – |"]
