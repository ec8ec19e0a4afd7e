"""Offline training (`selfcal train`): datasets of triplets, the loop, DDP plumbing, checkpoints.

Importing this package is light; the loop and its torch imports load on use. `default_model_path` lives in
selfcal_ros/assets_path.py and is re-exported here.
"""
from __future__ import annotations

from selfcal_ros.assets_path import DEFAULT_MODEL, default_model_path

__all__ = ["default_model_path", "DEFAULT_MODEL"]
