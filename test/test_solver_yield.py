"""The worker gives way to the image thread: GTSAM holds the GIL inside each call, so the window's
Levenberg-Marquardt runs one iteration per call and asks `pause` before each; the node's pause waits for its frame
queue to drain (FrameQueue.wait_idle)."""
from __future__ import annotations

import threading
import time

import gtsam
import numpy as np

from selfcal_ros.core.calib.window_ba import _optimize
from selfcal_ros.session import FrameQueue


def _graph() -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """A pose chain (yaw 0.3 rad and 1 m a step) started far off: nonlinear, several LM iterations."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), noise))
    step = gtsam.Pose3(gtsam.Rot3.Yaw(0.3), gtsam.Point3(1, 0, 0))
    rng = np.random.default_rng(0)
    for i in range(8):
        if i:
            graph.add(gtsam.BetweenFactorPose3(i - 1, i, step, noise))
        values.insert(i, gtsam.Pose3(gtsam.Rot3.Yaw(rng.normal(0, 0.5)), gtsam.Point3(*rng.normal(0, 2, 3))))
    return graph, values


def test_iterated_solve_matches_gtsam_optimize_and_pauses_before_each_iteration():
    graph, values = _graph()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(50)
    ref = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    calls = []
    got = _optimize(graph, values, 50, pause=lambda: calls.append(1))
    assert graph.error(values) > 1.0 and len(calls) >= 2        # a real solve from a bad start
    assert abs(graph.error(got) - graph.error(ref)) <= 1e-9 + 1e-6 * graph.error(ref)
    for k in range(8):
        assert got.atPose3(k).equals(ref.atPose3(k), 1e-6)


def test_frame_queue_is_idle_only_when_nothing_waits_or_is_being_ingested():
    q = FrameQueue(4)
    assert q.wait_idle(0.0)
    q.put("a")
    assert not q.wait_idle(0.01)                                # a frame waits
    assert q.get(0.0) == "a"
    assert not q.wait_idle(0.01)                                # taken, still being ingested
    threading.Timer(0.05, q.done).start()
    t0 = time.monotonic()
    assert q.wait_idle(2.0)                                     # woken by done(), not by the timeout
    assert time.monotonic() - t0 < 1.0
    for x in range(6):
        q.put(x)
    assert q.dropped == 2 and list(q.items) == [2, 3, 4, 5]     # full: the oldest go
