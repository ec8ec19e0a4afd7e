"""Where the bundled assets live (the default checkpoint); light, imports nothing of the package."""
from __future__ import annotations

from pathlib import Path

ASSETS = Path(__file__).resolve().parent / "assets"
DEFAULT_MODEL = ASSETS / "default_model" / "model.pt"


def default_model_path() -> Path:
    """The bundled default checkpoint (trained on synthetic data; see assets/default_model/MODEL.md)."""
    return DEFAULT_MODEL


__all__ = ["ASSETS", "DEFAULT_MODEL", "default_model_path"]
