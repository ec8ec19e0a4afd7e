"""Offline training (`selfcal train`): datasets of triplets, the loop, DDP plumbing, checkpoints.

Importing this package is light; the loop and its torch imports load on use.
"""
from __future__ import annotations

from pathlib import Path

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "assets" / "default_model" / "model.pt"


def default_model_path() -> Path:
    """The bundled default checkpoint (trained on synthetic data; see assets/default_model/MODEL.md)."""
    return DEFAULT_MODEL


__all__ = ["default_model_path", "DEFAULT_MODEL"]
