"""ONNX export of the depth and pose nets, the torch-vs-onnxruntime parity check, and `OnnxDepth`, a runner the
online calibrator can use in place of the frozen torch depth net.

Exported graphs (batch dimension dynamic, resolution fixed at the model's):
  depth.onnx: "image" (B, 3, H, W) float32 in [0, 1] -> "depth" (B, 1, H, W) z-depth in metres
  pose.onnx:  "pair"  (B, 6, H, W) = [earlier, later] RGB -> "T" (B, 4, 4) mapping points of the earlier frame's
              camera into the later one's (T_later_earlier); invert it for the other direction.
The model's size and depth range go into the ONNX metadata, so a runner needs nothing else.
`OnnxDepth` itself lives in selfcal_ros/core/onnx_depth.py (re-exported here).
"""
from __future__ import annotations

import copy
import json
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from selfcal_ros.core.model import SelfCalModel
from selfcal_ros.core.onnx_depth import OnnxDepth
from selfcal_ros.core.onnx_depth import session as _session
from selfcal_ros.errors import UserError

OPSET = 17

__all__ = ["OPSET", "OnnxDepth", "check_parity", "export_onnx"]


class _DepthGraph(nn.Module):
    def __init__(self, model: SelfCalModel):
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.model.predict_depth(image)


class _PoseGraph(nn.Module):
    def __init__(self, model: SelfCalModel):
        super().__init__()
        self.pose_net = model.pose_net

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        return self.pose_net(pair)


def _export(graph: nn.Module, example: torch.Tensor, path: Path, in_name: str, out_name: str, meta: dict) -> None:
    import onnx

    graph = graph.eval()  # the wrapper too: the exporter restores the *wrapper's* mode on the whole tree afterwards
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(graph, (example,), str(path), input_names=[in_name], output_names=[out_name],
                          dynamic_axes={in_name: {0: "batch"}, out_name: {0: "batch"}},
                          opset_version=OPSET, dynamo=False)
    proto = onnx.load(str(path))
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, str(v)
    onnx.save(proto, str(path))


def export_onnx(model: SelfCalModel, out_dir: str | Path, pose: bool = True) -> dict[str, Path]:
    """Write depth.onnx (and pose.onnx) into out_dir -> {"depth": path, "pose": path}."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the output folder {out_dir} ({e.strerror})") from None
    model = copy.deepcopy(model).cpu().float().eval()  # the caller's model keeps its device and mode
    cfg = model.config
    meta = {"selfcal_ros": "1", "width": cfg.width, "height": cfg.height, "min_depth": cfg.min_depth,
            "max_depth": cfg.max_depth, "encoder_layers": cfg.encoder_layers,
            "camera": json.dumps(model.camera().as_dict())}
    paths = {"depth": out_dir / "depth.onnx"}
    _export(_DepthGraph(model), torch.rand(1, 3, cfg.height, cfg.width), paths["depth"], "image", "depth", meta)
    if pose:
        paths["pose"] = out_dir / "pose.onnx"
        _export(_PoseGraph(model), torch.rand(1, 6, cfg.height, cfg.width), paths["pose"], "pair", "T", meta)
    return paths


def check_parity(model: SelfCalModel, paths: dict[str, Path], batch: int = 2, seed: int = 0,
                 images: torch.Tensor | None = None,
                 providers: Sequence[str] | None = ("CPUExecutionProvider",)) -> dict[str, float]:
    """Run torch and onnxruntime on the same inputs -> max abs / max relative differences of depth (and pose).

    images: optional (B, 3, H, W) real frames (random ones hide nothing about the graph, but real ones give
    representative depth values). providers: onnxruntime's, CPU by default (the check is of the exported graph,
    against torch on CPU; None = OnnxDepth's auto choice, CUDA when offered)."""
    model = copy.deepcopy(model).cpu().float().eval()
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    x = images if images is not None else torch.rand(batch, 3, cfg.height, cfg.width, generator=g)
    out: dict[str, float] = {}
    with torch.no_grad():
        ref = model.predict_depth(x).numpy()
    got = OnnxDepth(paths["depth"], providers=providers)(x.numpy())
    out["depth_max_abs"] = float(np.abs(got - ref).max())
    out["depth_max_rel"] = float((np.abs(got - ref) / np.abs(ref)).max())
    if "pose" in paths:
        pair = torch.cat([x, torch.roll(x, 1, dims=0)], dim=1)
        with torch.no_grad():
            ref_t = model.pose_net(pair).numpy()
        got_t = _session(paths["pose"], providers=providers).run(["T"], {"pair": pair.numpy()})[0]
        out["pose_max_abs"] = float(np.abs(got_t - ref_t).max())
    return out
