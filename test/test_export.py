"""ONNX export: torch and onnxruntime agree; the OnnxDepth runner; bad input to `selfcal export`."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from selfcal_ros.core.model import SelfCalModel
from selfcal_ros.export import OnnxDepth, check_parity, export_onnx
from train_helpers import H, W, tiny_checkpoint  # noqa: F401  (fixture)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, tiny_checkpoint):
    torch.set_num_threads(2)
    model = SelfCalModel.load_checkpoint(tiny_checkpoint)
    # A few train-mode passes give BatchNorm non-trivial running statistics, so parity covers them too.
    with torch.no_grad():
        model.train()
        for _ in range(3):
            model.predict_depth(torch.rand(2, 3, H, W))
            model.predict_pose(torch.rand(2, 3, H, W), torch.rand(2, 3, H, W))
        model.eval()
    return model, export_onnx(model, tmp_path_factory.mktemp("onnx"))


def test_torch_and_onnxruntime_agree(exported):
    model, paths = exported
    assert paths["depth"].is_file() and paths["pose"].is_file()
    parity = check_parity(model, paths, batch=3)
    assert parity["depth_max_rel"] < 1e-4, parity
    assert parity["pose_max_abs"] < 1e-5, parity


def test_onnx_depth_runner_matches_torch_for_numpy_and_torch_inputs(exported):
    model, paths = exported
    runner = OnnxDepth(paths["depth"])
    assert (runner.width, runner.height) == (W, H)
    img = torch.rand(2, 3, H, W, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = model.predict_depth(img)
    out_t = runner(img)
    out_np = runner(img.numpy())
    assert isinstance(out_t, torch.Tensor) and out_t.shape == (2, 1, H, W)
    assert isinstance(out_np, np.ndarray)
    assert torch.allclose(out_t, ref, rtol=1e-4, atol=1e-5)
    # The export leaves the caller's model where it was (eval mode, same weights).
    assert not model.training
    with pytest.raises(ValueError, match="must be"):
        runner(np.zeros((1, 3, H, W + 32), np.float32))


def test_export_cli_bad_checkpoint_is_one_clear_line(tmp_path):
    from conftest import run_cli

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    r = run_cli("export", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "not a selfcal_ros checkpoint" in r.stderr and "Traceback" not in r.stderr


def test_onnx_depth_uses_cuda_when_onnxruntime_offers_it_else_cpu(exported, monkeypatch):
    import onnxruntime as ort

    from selfcal_ros.core.onnx_depth import CPU, CUDA, default_providers

    _, paths = exported
    monkeypatch.setattr(ort, "get_available_providers", lambda: [CPU])
    assert default_providers() == [CPU]
    assert OnnxDepth(paths["depth"]).providers == [CPU]
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["TensorrtExecutionProvider", CUDA, CPU])
    assert default_providers() == [CUDA, CPU]
    assert OnnxDepth(paths["depth"], providers=[CPU]).providers == [CPU]  # an explicit choice wins
