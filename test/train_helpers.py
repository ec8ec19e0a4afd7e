"""Helpers for the training / evaluation / export tests: the smallest useful model config and a saved checkpoint."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.model import ModelConfig, SelfCalModel
from selfcal_ros.data.synthetic import default_K

W, H = 128, 64  # smallest size the 5-level encoder handles comfortably (multiples of 32)


def light_kwargs() -> dict:
    """ModelConfig overrides that make the nets cheap on 2 CPU cores (a channel multiplier when the core has one)."""
    names = {f.name for f in dataclasses.fields(ModelConfig)}
    return {"encoder_width": 0.25} if "encoder_width" in names else {}


def light_cli_args() -> list[str]:
    return ["--encoder-width", "0.25"] if light_kwargs() else []


def true_camera(width: int = W, height: int = H) -> PinholeCamera:
    return PinholeCamera.from_K(default_K(width, height), width, height)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> "Path":  # noqa: F821
    """An untrained 192x64 model whose K is the synthetic truth with fx 10 % too large."""
    torch.manual_seed(0)
    t = true_camera()
    nominal = PinholeCamera(W, H, t.fx * 1.1, t.fy, t.cx, t.cy)
    model = SelfCalModel(ModelConfig(width=W, height=H, aspect_tie=False, **light_kwargs()), nominal=nominal)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    model.save_checkpoint(path)
    return path
