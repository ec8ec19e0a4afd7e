"""`OnnxDepth`: the exported depth net through onnxruntime, a runner the online calibrator can use in place of the
frozen torch depth net (see selfcal_ros/export.py for the export). onnxruntime is imported on use.

Sessions run on CUDA when onnxruntime offers the CUDAExecutionProvider (the onnxruntime-gpu build), else on CPU.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from selfcal_ros.errors import UserError

CUDA = "CUDAExecutionProvider"
CPU = "CPUExecutionProvider"


def default_providers() -> list[str]:
    """CUDA then CPU when onnxruntime offers the CUDA provider, else CPU only."""
    import onnxruntime as ort

    return [CUDA, CPU] if CUDA in ort.get_available_providers() else [CPU]


def session(path: str | Path, threads: int | None = None, providers: Sequence[str] | None = None) -> Any:
    """An onnxruntime InferenceSession for `path`; providers None = `default_providers()`. UserError when the
    file is missing or not a loadable ONNX model."""
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise UserError(f"ONNX model not found: {path}")
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    chosen = list(providers) if providers is not None else default_providers()
    try:
        return ort.InferenceSession(str(path), opts, providers=chosen)
    except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types for bad files
        raise UserError(f"{path} is not a loadable ONNX model ({type(e).__name__})") from None


class OnnxDepth:
    """The exported depth net through onnxruntime: `runner(img (B, 3, H, W) float [0, 1]) -> depth (B, 1, H, W)`.

    Accepts numpy or torch and returns the same kind (torch on the input's device). H, W must be the exported size
    (`.width`, `.height`); the calibrator freezes depth, so this is all it needs from the depth net.
    providers: onnxruntime execution providers; None (auto) = CUDA when offered, falling back to CPU.
    """

    def __init__(self, path: str | Path, threads: int | None = None, providers: Sequence[str] | None = None):
        self.session = session(path, threads, providers)
        self.providers: list[str] = list(self.session.get_providers())
        meta = self.session.get_modelmeta().custom_metadata_map
        self.width = int(meta.get("width", 0)) or None
        self.height = int(meta.get("height", 0)) or None
        self.path = Path(path)

    def __call__(self, img: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        is_torch = isinstance(img, torch.Tensor)
        x = img.detach().cpu().float().numpy() if is_torch else np.asarray(img, dtype=np.float32)
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"image must be (B, 3, H, W), got {x.shape}")
        if self.width and (x.shape[2], x.shape[3]) != (self.height, self.width):
            raise ValueError(f"image must be {self.height}x{self.width} for {self.path.name}, got "
                             f"{x.shape[2]}x{x.shape[3]}")
        depth = self.session.run(["depth"], {"image": np.ascontiguousarray(x)})[0]
        return torch.from_numpy(depth).to(img.device) if is_torch else depth


__all__ = ["OnnxDepth", "default_providers", "session"]
