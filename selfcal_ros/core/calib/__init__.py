"""Calibration over a keyframe window: the multi-view front end (tracks.py) and estimators (window_ba.py)."""
