"""One camera abstraction: `Camera` (base.py), and the registry of the camera models by name (registry.py).

The concrete classes stay beside their torch models: PinholeCamera in core/camera.py, DistortedPinhole (a pinhole
with a plumb_bob / rational lens) in core/distortion.py, FisheyeCamera (ucm, eucm, ds) in core/fisheye_camera.py.
This package only imports base.py itself, so that those modules can subclass Camera without an import cycle.
"""
from selfcal_ros.core.cameras.base import Camera

__all__ = ["Camera"]
