"""The ONNX export and its ONNX Runtime runners: every graph against its torch module (within
1e-4 on fixed inputs), the checks of an export folder, and `s3tracker export`'s refusals."""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import load_benchmark, texture, write_moving_video
from s3tracker.cli import main
from s3tracker.errors import InputError
from s3tracker.model.checkpoint import load_model, read_checkpoint, save_checkpoint
from s3tracker.model.fine import MARGIN, FineConfig, FineMatcher, load_fine
from s3tracker.model.onnx_export import atomic_folder
from s3tracker.model.onnx_manifest import GRAPHS, MANIFEST, TOLERANCE, packaged_weights, sha256_file
from s3tracker.model.onnx_runtime import OnnxFineNet, OnnxS3Net, OnnxVisibilityNet
from s3tracker.model.visibility import load_visibility


def _runners(folder: Path, **checkpoints):
    return (OnnxS3Net(folder, checkpoints.get("checkpoint")), OnnxFineNet(folder, checkpoints.get("fine")),
            OnnxVisibilityNet(folder, checkpoints.get("visibility")),
            OnnxVisibilityNet(folder, checkpoints.get("report"), graph="report"))


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory) -> Path:
    """One export of the packaged weights by the CLI, shared by the module's tests."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    out = tmp_path_factory.mktemp("onnx") / "export"
    assert main(["export", "--onnx", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def torch_nets():
    return (load_model(packaged_weights("s3net")), load_fine(packaged_weights("fine")),
            load_visibility(packaged_weights("visibility")), load_visibility(packaged_weights("report")))


@pytest.fixture(scope="module")
def runners(export_dir):
    return _runners(export_dir)


def _images(*shape: int, seed: int = 0) -> torch.Tensor:
    """(n, 3, h, w) smooth random textures in [0, 1], a fixed input per seed."""
    n, _, h, w = shape
    return torch.stack([torch.from_numpy(texture(h, w, seed + i)).permute(2, 0, 1).float() / 255 for i in range(n)])


def _close(a: torch.Tensor, b: torch.Tensor) -> float:
    assert a.shape == b.shape and a.dtype == b.dtype == torch.float32
    return float((a - b).abs().max())


def test_export_writes_every_graph_with_config_and_checksums(export_dir, torch_nets):
    names = sorted(p.name for p in export_dir.iterdir())
    assert names == sorted([MANIFEST] + [f"{g}.{ext}" for g in GRAPHS for ext in ("onnx", "json")])
    manifest = json.loads((export_dir / MANIFEST).read_text())
    net, fine, vis, report = torch_nets
    configs = {"encoder": net.config, "pair": net.config, "fine": fine.config, "visibility": vis.config,
               "report": report.config}
    for name, spec in GRAPHS.items():
        entry = manifest["graphs"][name]
        assert entry["onnx_sha256"] == sha256_file(export_dir / f"{name}.onnx")
        assert entry["checkpoint_sha256"] == sha256_file(packaged_weights(spec.kind))
        info = json.loads((export_dir / f"{name}.json").read_text())
        assert info["config"] == json.loads(json.dumps(configs[name].to_dict()))
        assert info["checkpoint"]["sha256"] == entry["checkpoint_sha256"]
    # no temporary folder is left beside the export
    assert [p.name for p in export_dir.parent.iterdir()] == ["export"]


def test_encoder_graph_matches_torch(runners, torch_nets):
    net = torch_nets[0]
    h, w = net.config.image_size
    for images in (_images(1, 3, h, w), _images(2, 3, h // 2, w // 2, seed=5)):     # batch, H, W dynamic
        with torch.inference_mode():
            assert _close(runners[0].encode(images), net.encode(images)) <= TOLERANCE
    assert runners[0].config == net.config


def test_pair_graph_matches_torch(runners, torch_nets):
    net = torch_nets[0]
    h, w = net.config.image_size
    with torch.inference_mode():
        e0, e1 = net.encode(_images(1, 3, h, w, seed=1)), net.encode(_images(1, 3, h, w, seed=2))
        got, want = runners[0].pair(e0, e1), net.pair(e0, e1)
    assert max(_close(a, b) for a, b in zip(got, want)) <= TOLERANCE
    with pytest.raises(ValueError, match="pair graph takes"):
        runners[0].pair(e0[..., :-1], e1[..., :-1])


def test_fine_graph_matches_torch_and_serves_the_fine_matcher(runners, torch_nets):
    fine, onnx_fine = torch_nets[1], runners[1]
    assert onnx_fine.config == fine.config and torch.equal(onnx_fine.scale, fine.scale.detach())
    big, small = (2 * r + 1 + 2 * MARGIN for r in (fine.config.radius, 4))
    g = torch.Generator().manual_seed(3)
    with torch.inference_mode():
        for n, hh, ww in ((6, big, big), (1, small, small), (2, small, big)):
            x = torch.rand(n, 3, hh, ww, generator=g)
            assert _close(onnx_fine(x), fine(x)) <= TOLERANCE
        frame = _images(1, 3, 256, 320, seed=7)
        xy = torch.tensor([[60.0, 50.0], [160.5, 128.25], [250.0, 200.0]])
        guess = xy + torch.tensor([[2.0, -1.0], [-1.5, 0.5], [0.0, 2.5]])
        results = []
        for net in (fine, onnx_fine):
            m = FineMatcher(net)
            results.append(m.match([m.reference(frame, xy)], frame, guess))
    (xy0, fb0, *_), (xy1, fb1, *_) = results
    assert float((xy0 - xy1).abs().max()) < 1e-3 and float((fb0 - fb1).abs().max()) < 1e-3


@pytest.mark.parametrize("which", [2, 3], ids=["visibility", "report"])
def test_classifier_graphs_match_torch(which, runners, torch_nets):
    vis, onnx_vis = torch_nets[which], runners[which]
    p = vis.patch_size
    assert onnx_vis.patch_size == p and onnx_vis.config == vis.config
    ref, cur = _images(5, 3, p, p, seed=10), _images(5, 3, p, p, seed=20)
    cur[:2] = ref[:2]
    with torch.inference_mode():
        assert _close(onnx_vis(ref, cur), vis(ref, cur)) <= TOLERANCE
        assert _close(onnx_vis.probability(ref, cur, chunk=2), vis.probability(ref, cur)) <= TOLERANCE
    assert onnx_vis.probability(ref[:0], cur[:0]).shape == (0,)
    with pytest.raises(ValueError, match="expected ref and cur"):
        onnx_vis(ref[:, :, :8], cur[:, :, :8])


@pytest.mark.parametrize("case, message", [
    ("no-folder", "no such folder"),
    ("no-manifest", "is not an ONNX export"),
    ("garbage-manifest", "unreadable"),
    ("other-format", "has format 0"),
    ("graph-not-listed", "lists no visibility graph"),
    ("graph-missing", "fine.onnx is missing"),
    ("graph-changed", "encoder.onnx does not match its checksum"),
    ("config-changed", "fine.json does not match its checksum"),
])
def test_a_wrong_or_incomplete_export_is_refused(case, message, export_dir, tmp_path):
    d = tmp_path / "export"
    shutil.copytree(export_dir, d)
    manifest = json.loads((d / MANIFEST).read_text())
    if case == "no-folder":
        shutil.rmtree(d)
    elif case == "no-manifest":
        (d / MANIFEST).unlink()
    elif case == "garbage-manifest":
        (d / MANIFEST).write_bytes(b"\x00{not json")
    elif case == "other-format":
        (d / MANIFEST).write_text(json.dumps({**manifest, "format": 0}))
    elif case == "graph-not-listed":
        del manifest["graphs"]["visibility"]
        (d / MANIFEST).write_text(json.dumps(manifest))
    elif case == "graph-missing":
        (d / "fine.onnx").unlink()
    elif case == "graph-changed":
        with open(d / "encoder.onnx", "ab") as f:
            f.write(b"\x00")
    elif case == "config-changed":
        info = json.loads((d / "fine.json").read_text())
        (d / "fine.json").write_text(json.dumps({**info, "log_scale": 0.0}))
    with pytest.raises(InputError, match=message) as err:
        _runners(d)
    assert "\n" not in str(err.value)


def test_a_graph_from_other_weights_is_refused(export_dir, tmp_path):
    config, state, _, _ = read_checkpoint(packaged_weights("fine"), kind="fine", config_type=FineConfig)
    state = {k: v + 0.01 if k == "log_scale" else v for k, v in state.items()}
    other = save_checkpoint(tmp_path / "other.safetensors", config, state, kind="fine")
    with pytest.raises(InputError, match="exported from other weights than .*--fine-checkpoint"):
        OnnxFineNet(export_dir, other)
    with pytest.raises(InputError, match="no such checkpoint"):
        OnnxS3Net(export_dir, tmp_path / "absent.safetensors")
    with pytest.raises(InputError, match="exported from other weights"):
        OnnxVisibilityNet(export_dir, packaged_weights("fine"))


def test_missing_packages_are_one_line_exit_2(monkeypatch, tmp_path, capsys, export_dir):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)          # import fails as if not installed
    with pytest.raises(InputError, match=r"onnxruntime backend needs the 'onnxruntime' package.*\[onnx\]"):
        OnnxFineNet(export_dir)
    monkeypatch.setitem(sys.modules, "onnx", None)
    out = tmp_path / "export"
    assert main(["export", "--onnx", str(out)]) == 2
    err = capsys.readouterr().err
    assert "needs the 'onnx' package" in err and err.count("\n") == 1
    assert not out.exists() and not list(tmp_path.iterdir())


@pytest.mark.parametrize("case, message", [
    ("no-parent", "output folder does not exist"),
    ("not-a-checkpoint", "not a safetensors checkpoint"),
    ("wrong-kind", "expected 'fine'"),
    ("foreign-folder", "is not an ONNX export"),
    ("a-file", "is a file"),
])
def test_export_refuses_bad_input_with_exit_2_and_writes_nothing(case, message, export_dir, tmp_path, capsys):
    out, extra = tmp_path / "export", []
    shutil.copytree(export_dir, out)                              # an earlier export must survive a failed one
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    if case == "no-parent":
        out = tmp_path / "absent" / "export"
    elif case == "not-a-checkpoint":
        (tmp_path / "bad.safetensors").write_bytes(b"garbage" * 10)
        extra = ["--checkpoint", str(tmp_path / "bad.safetensors")]
    elif case == "wrong-kind":
        extra = ["--fine-checkpoint", str(packaged_weights("visibility"))]
    elif case == "foreign-folder":
        out = tmp_path / "mine"
        out.mkdir()
        (out / "notes.txt").write_text("keep")
    elif case == "a-file":
        out = tmp_path / "file"
        out.write_text("keep")
    assert main(["export", "--onnx", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("s3tracker: error:")
    assert {p.name: p.read_bytes() for p in (tmp_path / "export").iterdir()} == before
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())      # no temporary folder left
    if case == "foreign-folder":
        assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_atomic_folder_replaces_an_earlier_export_only_on_success(tmp_path):
    out = tmp_path / "export"
    with atomic_folder(out) as tmp:
        (tmp / MANIFEST).write_text("first")
    with pytest.raises(RuntimeError):
        with atomic_folder(out) as tmp:
            (tmp / MANIFEST).write_text("half")
            raise RuntimeError("failed mid-way")
    assert (out / MANIFEST).read_text() == "first"
    with atomic_folder(out) as tmp:
        (tmp / MANIFEST).write_text("second")
        (tmp / "encoder.onnx").write_bytes(b"x")
    assert (out / MANIFEST).read_text() == "second" and (out / "encoder.onnx").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["export"]


@pytest.mark.slow
def test_the_tracker_on_backend_onnxruntime_gives_the_torch_tracks(export_dir, tmp_path):
    """backend="onnxruntime" runs the tracker on the runners: tracks within 0.05 px of torch's
    on a short clip, the same flags; `track --backend onnxruntime --onnx DIR` likewise."""
    from s3tracker.data.queries import grid_queries
    from s3tracker.data.synthetic import render_clip
    from s3tracker.tracking.s3 import S3Tracker

    clip = render_clip(1000, 6, 320, 256, crf=18)
    queries = grid_queries(4, 320, 256)
    ref = S3Tracker.load().track(clip.frames, queries)
    tracker = S3Tracker.load(backend="onnxruntime", onnx=export_dir)
    assert isinstance(tracker.model, OnnxS3Net) and isinstance(tracker.classifier, OnnxVisibilityNet)
    assert isinstance(tracker.reporter, OnnxVisibilityNet)
    got = tracker.track(clip.frames, queries)
    assert np.abs(got.tracks - ref.tracks).max() <= 0.05
    assert np.array_equal(got.visible, ref.visible)
    assert np.abs(got.visible_prob - ref.visible_prob).max() <= 1e-3
    video, out = write_moving_video(tmp_path / "clip.mp4", frames=6), tmp_path / "t.npz"
    assert main(["track", str(video), "--grid", "3", "--backend", "onnxruntime", "--onnx", str(export_dir),
                 "--output", str(out)]) == 0
    assert np.load(out)["tracks"].shape == (6, 9, 2)


@pytest.mark.parametrize("extra, message", [(["--tracker", "lk", "--backend", "onnxruntime"], "s3 trackers only"),
                                            (["--onnx", "DIR"], "onnxruntime' only"),
                                            (["--backend", "onnxruntime", "--onnx", "MISSING"], "MISSING")])
def test_a_backend_asked_for_wrongly_is_one_line_exit_2(extra, message, tmp_path, capsys):
    video = write_moving_video(tmp_path / "v.mp4", frames=3)
    extra = [str(tmp_path / e) if e in ("DIR", "MISSING") else e for e in extra]
    assert main(["track", str(video), "--grid", "2", "--output", str(tmp_path / "o.npz"), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and not (tmp_path / "o.npz").exists()


def test_speed_benchmark_prints_every_network(export_dir, tmp_path, monkeypatch, capsys):
    bench = load_benchmark("onnx_speed")
    out = tmp_path / "speed.json"
    monkeypatch.setattr(sys, "argv", ["onnx_speed.py", "--export", str(export_dir), "--points", "3",
                                      "--repeats", "1", "--warmup", "0", "--threads", "1", "--json", str(out)])
    assert bench.main() == 0
    table = capsys.readouterr().out
    assert "| encoder (1, 3, 256, 320) |" in table and "| frame (" in table
    rows = json.loads(out.read_text())["rows"]
    assert [r["network"].split()[0] for r in rows] == ["encoder", "pair", "fine", "fine", "visibility"]
    assert all(r["torch_ms"] > 0 and r["onnxruntime_ms"] > 0 and r["max_abs_diff"] <= TOLERANCE for r in rows)


def test_a_reporter_that_is_the_classifier_is_loaded_once_on_either_backend(export_dir):
    from s3tracker.tracking.s3 import S3Tracker

    same = packaged_weights("visibility")
    onnx = S3Tracker.load(backend="onnxruntime", onnx=export_dir, report_checkpoint=same)
    assert isinstance(onnx.classifier, OnnxVisibilityNet) and onnx.reporter is None
    assert S3Tracker.load(report_checkpoint=same).reporter is None
