"""GTSAM's cheirality lines (C++ std::cout) are silenced while a window solve runs, and only then."""
from __future__ import annotations

import os

import gtsam
import numpy as np
from gtsam.symbol_shorthand import K, L, X

from selfcal_ros.core.calib.quiet import cpp_stdout_silenced


def _behind_the_camera_error() -> float:
    """A GeneralSFMFactor2 whose landmark sits behind its camera: GTSAM prints a CheiralityException line."""
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.GeneralSFMFactor2Cal3_S2(gtsam.Point2(10.0, 20.0), gtsam.noiseModel.Isotropic.Sigma(2, 1.0),
                                             X(0), L(0), K(0)))
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose3())
    values.insert(L(0), gtsam.Point3(0.1, 0.2, -5.0))          # z < 0: behind the camera
    values.insert(K(0), gtsam.Cal3_S2(100.0, 100.0, 0.0, 32.0, 16.0))
    return graph.error(values)


def test_cheirality_lines_are_silenced_inside_and_printed_outside(capfd):
    with cpp_stdout_silenced():
        with cpp_stdout_silenced():                             # nested (two solves at once): still silent
            inner = _behind_the_camera_error()
        os.write(1, b"fd 1 inside\n")
    assert np.isfinite(inner)
    out = capfd.readouterr().out
    assert "Cheirality" not in out and "fd 1 inside" not in out      # fd 1 is silent inside
    _behind_the_camera_error()
    os.write(1, b"after\n")
    out = capfd.readouterr().out
    assert "CheiralityException" in out and "after" in out      # and restored afterwards
