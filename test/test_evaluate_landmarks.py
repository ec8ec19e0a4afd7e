"""Depth on real frames without a depth sensor: the window bundle's landmarks as the reference
(`selfcal evaluate --data landmarks`). The reference itself is checked against a renderer's true depth."""
from __future__ import annotations

import json

import numpy as np

from conftest import run_cli
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.data.synthetic import generate
from selfcal_ros.evaluate.landmarks import landmark_depths, sparse_depth_metrics


def test_landmark_reference_matches_the_true_depth_on_synthetic_frames():
    """Straight driving at 640x192 (seed 5, 24 frames), K held at the truth: the bundle's landmarks, median
    scaled, are the renderer's depth within AbsRel 0.12 (measured 0.072; seed 6: 0.101; at 1242x375 0.03-0.07 per keyframe), so the
    true depth scores that well against them and a depth map that ignores the scene (a constant) much worse."""
    seq = generate("straight", 24, 5, 640, 192)
    K = seq.K
    refs = landmark_depths(list(seq.images), PinholeCamera(640, 192, K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    truth = sparse_depth_metrics(lambda i: seq.depth[i], refs, (640, 192))
    const = sparse_depth_metrics(lambda i: np.ones_like(seq.depth[i]), refs, (640, 192))
    assert truth["images"] >= 10 and truth["points"] >= 1000, truth
    assert truth["abs_rel"] < 0.12 and truth["a1"] > 0.85, truth
    assert const["abs_rel"] > 2 * truth["abs_rel"], (const, truth)


def test_evaluate_landmarks_on_the_shared_real_frames(kitti_drive, tmp_path):
    """The moving first 30 of the 78 real KITTI frames (never trained on: MODEL.md): one table row and the JSON.
    The reference is geometry alone: started from another constant depth (40 m instead of 15), the keyframes'
    landmarks keep their shape (median-normalised z; measured: 17 of 23 keyframes within 1 %, the worst 16 %, in
    the last keyframes, whose points are seen least). Too few frames is one clear line."""
    from selfcal_ros.data.kitti import load_drive, load_image

    out = tmp_path / "lm.json"
    r = run_cli("evaluate", "--data", "landmarks", "--drive", str(kitti_drive), "--frame-range", "0-29",
                "--json", str(out))
    assert r.returncode == 0, r.stderr
    assert "landmarks" in r.stdout and "AbsRel" in r.stdout
    m = json.loads(out.read_text())["depth"]["landmarks"]
    assert m["images"] >= 20 and m["points"] >= 1000, m
    drive = load_drive(kitti_drive)
    images = [load_image(p) for p in drive.image_paths[:30]]
    K = drive.K
    cam = PinholeCamera(drive.width, drive.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    a = {x.frame: x for x in landmark_depths(images, cam)}
    b = {x.frame: x for x in landmark_depths(images, cam, init_depth=40.0)}
    diffs = []
    for f in set(a) & set(b):
        common, ia, ib = np.intersect1d(a[f].ids, b[f].ids, return_indices=True)
        if len(common) >= 20:
            za, zb = a[f].z[ia], b[f].z[ib]
            diffs.append(float(np.median(np.abs((za / np.median(za)) / (zb / np.median(zb)) - 1))))
    assert len(diffs) >= 20 and np.median(diffs) < 0.01 and np.mean(np.array(diffs) < 0.03) >= 0.7, diffs
    r = run_cli("evaluate", "--data", "landmarks", "--drive", str(kitti_drive), "--frame-range", "0-3")
    assert r.returncode == 2 and "at least 6" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_landmarks_need_a_drive():
    r = run_cli("evaluate", "--data", "landmarks")
    assert r.returncode == 2 and "--drive" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
