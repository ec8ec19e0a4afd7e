"""One camera abstraction: `Camera` (base.py) and its models by name (registry.py).

- models.py: the torch `CameraModel` interface and the pinhole model; fisheye_models.py: UCM, EUCM, Double Sphere
  and the Kannala-Brandt (equidistant) fitting target.
- pinhole.py: PinholeCamera; distorted.py: LensDistortion (plumb_bob, rational_polynomial) and DistortedPinhole;
  fisheye.py: FisheyeCamera (ucm, eucm, ds), with fisheye_fit.py's fits to and from the equidistant CameraInfo.
- calib_file.py: ROS camera_info YAML files.

This package imports only base.py itself, so that the modules can subclass Camera without an import cycle.
"""
from selfcal_ros.core.cameras.base import Camera

__all__ = ["Camera"]
