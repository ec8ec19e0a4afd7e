"""`CalibrationState`: the calibrator's K, in one place (docs/DESIGN.md §2, "The life of K").

- nominal: the camera_info's K, at its own resolution. The plausibility bounds refer to it.
- reference: where learning starts and what a reset returns to. That is the nominal, or a resumed or externally
  set calibration.
- published: the last accepted K, at the incoming image resolution.

The calibrator owns the state and changes it only through the transitions below, under its lock. The gate reads
it, and so do the session and the replay. Nothing else keeps a copy.
"""
from __future__ import annotations

from selfcal_ros.core.cameras.base import Camera


def at_size(cam: Camera, size: tuple[int, int] | None) -> Camera:
    """`cam` at (width, height) `size` (the pixel-centre scaling rule of `scaled`); unchanged for None."""
    if size is None or (cam.width, cam.height) == tuple(size):
        return cam
    return cam.scaled(*size)


class CalibrationState:
    def __init__(self, nominal: Camera, start: Camera | None = None) -> None:
        self.nominal = nominal
        self.reference = start if start is not None else nominal
        self.published = self.reference
        self.image_size: tuple[int, int] | None = None

    def nominal_at(self, width: int, height: int) -> Camera:
        return at_size(self.nominal, (width, height))

    def accept(self, camera: Camera) -> None:
        """A gate decision to publish `camera` (at the image size)."""
        self.published = camera

    def resize(self, size: tuple[int, int]) -> None:
        """The images now come at `size`: the published K follows them."""
        self.image_size = size
        self.published = at_size(self.published, size)

    def set_nominal(self, nominal: Camera) -> None:
        """A new camera_info: only the bounds move. The published K and the reference are kept."""
        self.nominal = nominal

    def reset(self, nominal: Camera | None = None) -> None:
        """Back to the nominal, or to a new one: it becomes the reference and is published."""
        if nominal is not None:
            self.nominal = nominal
        self.reference = self.nominal
        self.published = at_size(self.nominal, self.image_size)

    def set_reference(self, camera: Camera) -> None:
        """An external calibration becomes the nominal the bounds refer to, the reference and the published K."""
        self.reset(camera)
