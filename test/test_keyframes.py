"""Keyframe selection by measured motion, and the triplet buffer's time-gap, capacity and hold-out rules."""
from __future__ import annotations

import numpy as np
import pytest

from selfcal_ros.core.keyframes import Keyframe, KeyframeSelector, TripletBuffer, image_motion


def textured(h: int = 96, w: int = 320, seed: int = 0) -> np.ndarray:
    """A random-blob grey image with plenty of corners, (h, w) uint8."""
    import cv2

    rng = np.random.default_rng(seed)
    img = (rng.uniform(0, 255, (h // 4, w // 4))).astype(np.uint8)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)


def shift(img: np.ndarray, dx: int) -> np.ndarray:
    return np.roll(img, dx, axis=1)


def test_image_motion_measures_a_shift():
    img = textured()
    assert image_motion(img, img) == pytest.approx(0.0, abs=0.05)
    assert image_motion(img, shift(img, 3)) == pytest.approx(3.0, abs=0.3)


def test_selector_skips_stationary_and_keeps_moving_frames():
    img = textured()
    sel = KeyframeSelector(min_motion_px=1.0)
    assert sel.offer(img)[0]                       # the first frame is always a keyframe
    rng = np.random.default_rng(1)
    noisy = np.clip(img.astype(int) + rng.integers(-2, 3, img.shape), 0, 255).astype(np.uint8)
    keep, motion = sel.offer(noisy)
    assert not keep and motion < 1.0               # sensor noise is not motion
    assert sel.offer(shift(img, 2))[0]


def test_selector_accumulates_slow_motion_against_the_last_keyframe():
    img = textured()
    sel = KeyframeSelector(min_motion_px=1.5)
    sel.offer(img)
    # 1 px per frame: frame 1 is too close to the keyframe, frame 2 (2 px from it) is kept.
    assert not sel.offer(shift(img, 1))[0]
    assert sel.offer(shift(img, 2))[0]


def kf(i: int, t: float) -> Keyframe:
    return Keyframe(i, t, None)


def test_buffer_makes_consecutive_triplets_and_breaks_on_time_gaps():
    buf = TripletBuffer(capacity=10, max_gap_s=0.5, holdout_every=0)
    stamps = [0.0, 0.1, 0.2, 0.3, 1.5, 1.6, 1.7]
    made = [buf.push(kf(i, t)) for i, t in enumerate(stamps)]
    trip = [tuple(f.index for f in t.frames) for t in made if t is not None]
    # No triplet spans the 1.2 s gap between frames 3 and 4.
    assert trip == [(0, 1, 2), (1, 2, 3), (4, 5, 6)]
    assert buf.gaps == 1


def test_buffer_capacity_and_holdout():
    buf = TripletBuffer(capacity=8, max_gap_s=1.0, holdout_every=4)
    for i in range(20):
        buf.push(kf(i, 0.1 * i))
    assert len(buf) == 8
    ids = [t.id for t in buf.triplets]
    assert ids == list(range(10, 18))                  # the oldest were dropped
    held = buf.held_out(10)
    assert [t.id for t in held] == [11, 15]            # every 4th triplet
    assert all(not t.held_out for t in buf.train())
    assert len(buf.train()) + len(held) == 8
    buf.clear()
    assert len(buf) == 0 and buf.push(kf(99, 10.0)) is None   # the chain restarts after a clear
