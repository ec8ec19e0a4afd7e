"""Model loading for the node and `selfcal replay`: the checkpoint (or the bundled default), the device, the
optional onnxruntime depth runner, and the OnlineCalibrator built from the parameter table.

Outside core on purpose: this is where the bundled model path, the checkpoint and the ONNX runner come together.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from selfcal_ros.assets_path import default_model_path
from selfcal_ros.core.calibrator import Camera, CalibratorConfig, DepthFn, OnlineCalibrator
from selfcal_ros.core.cameras.distorted import LensDistortion
from selfcal_ros.errors import UserError


def resolve_device(name: str) -> torch.device:
    """"auto" -> cuda when available, else cpu; "cuda" without a GPU is a UserError."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("device 'cuda' requested but torch sees no CUDA device (use device:=auto or cpu)")
    return torch.device(name)


@dataclass
class LoadedModel:
    """A loaded checkpoint, the device it sits on, the optional ONNX depth runner, and where it came from."""
    model: torch.nn.Module
    device: torch.device
    depth_fn: DepthFn | None
    path: str


def load_model(params: dict[str, Any]) -> LoadedModel:
    """The checkpoint named by params["model_path"] (empty: the bundled default) on params["device"], and the
    onnxruntime depth runner when depth_backend is onnx. UserError when missing or invalid."""
    from selfcal_ros.core.model import SelfCalModel

    path = params.get("model_path") or ""
    if not path:
        path = str(default_model_path())
        if not Path(path).is_file():
            raise UserError(f"the bundled default model is missing ({path}); pass model_path")
    device = resolve_device(params.get("device", "auto"))
    if params.get("threads"):
        torch.set_num_threads(int(params["threads"]))  # process-wide: the node / replay process only
    model = SelfCalModel.load_checkpoint(path, map_location=device)
    # torch's first optimizer imports torch._dynamo (1.6 s on 2 cores): here, at load, and not when the node
    # builds its calibrator on the first image, where the frame queue overflowed meanwhile (5 of 60 frames lost).
    importlib.import_module("torch._dynamo")
    depth_fn = None
    if params.get("depth_backend") == "onnx":
        from selfcal_ros.core.onnx_depth import OnnxDepth

        onnx_path = params.get("onnx_depth_path") or str(Path(path).with_name("depth.onnx"))
        depth_fn = OnnxDepth(onnx_path)
    return LoadedModel(model, device, depth_fn, path)


def calibrator_from_params(params: dict[str, Any], nominal: Camera, start: Camera | None = None,
                           loaded: LoadedModel | None = None, distortion: LensDistortion | None = None
                           ) -> OnlineCalibrator:
    """The calibrator that the node and `selfcal replay` both run, configured from the parameter table;
    distortion: the nominal CameraInfo's lens (held)."""
    loaded = loaded or load_model(params)
    return OnlineCalibrator(loaded.model, nominal, CalibratorConfig.from_params(params), start=start,
                            device=loaded.device, depth_fn=loaded.depth_fn, distortion=distortion)


__all__ = ["LoadedModel", "calibrator_from_params", "load_model", "resolve_device"]
