"""KITTI raw drives and odometry sequences -> bags (mcap, sqlite3, grey cameras, a given nominal K), calib/timestamp
parsing, split files, bad folders."""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import run_cli
from selfcal_ros.data import kitti
from selfcal_ros.data.bags import INFO_TOPIC, TRUTH_TOPIC, read_camera_info, read_frames
from selfcal_ros.errors import UserError

KITTI_K = [721.5377, 721.5377, 609.5593, 172.8540]


def _fx_fy_cx_cy(info: dict) -> list[float]:
    k = info["k"]
    return [k[0], k[4], k[2], k[5]]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_kitti2bag_78_frames(kitti_drive, tmp_path, storage):
    out = tmp_path / f"drive.{storage}"
    r = run_cli("kitti2bag", str(kitti_drive), str(out), "--storage", storage, "--nominal-error", "0.02")
    assert r.returncode == 0, r.stderr
    first_png = cv2.cvtColor(cv2.imread(str(kitti_drive / "image_02" / "data" / "0000000000.png")), cv2.COLOR_BGR2RGB)
    n, stamps = 0, []
    for f in read_frames(out):
        assert f.image.shape == (375, 1242, 3) and f.encoding == "rgb8" and f.frame_id == "camera_color_left"
        if n == 0:
            assert np.array_equal(f.image, first_png)
        stamps.append(f.stamp_ns)
        n += 1
    assert n == 78
    assert np.all(np.diff(stamps) == 100_000_000)          # no timestamps.txt: 10 Hz from the drive's date
    truth = read_camera_info(out, TRUTH_TOPIC)
    np.testing.assert_allclose(_fx_fy_cx_cy(truth), KITTI_K, rtol=0, atol=1e-9)
    assert (truth["width"], truth["height"]) == (1242, 375)
    nominal = _fx_fy_cx_cy(read_camera_info(out, INFO_TOPIC))
    # focal off by the error (fx and fy alike), principal point by a fifth of it (data.camerainfo.perturb_K)
    np.testing.assert_allclose(np.abs(np.array(nominal) / KITTI_K - 1), [0.02, 0.02, 0.004, 0.004], rtol=1e-9)


def _grey_drive(kitti_drive: Path, root: Path, frames: int = 3, calib_text: str | None = None) -> Path:
    """A drive with image_00 (grey) made from the shared colour frames, timestamps.txt, and a minimal calib."""
    drive = root / "2011_09_26" / "2011_09_26_drive_0001_sync"
    data = drive / "image_00" / "data"
    data.mkdir(parents=True)
    for i in range(frames):
        img = cv2.imread(str(kitti_drive / "image_02" / "data" / f"{i:010d}.png"), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(data / f"{i:010d}.png"), img[::3, ::3])            # any image size
    (drive / "image_00" / "timestamps.txt").write_text(
        "".join(f"2011-09-26 13:02:25.{100000000 * i + 123456789:09d}\n" for i in range(frames)))
    if calib_text is None:
        # Only the fields needed: P_rect_00 and S_rect_00 (at the full size, so K must be scaled to the images).
        calib_text = ("S_rect_00: 1.242000e+03 3.750000e+02\nP_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 "
                      "0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 "
                      "1.000000e+00 0.000000e+00\n")
    (drive.parent / "calib_cam_to_cam.txt").write_text(calib_text)
    return drive


def test_grey_camera_converts_to_mono8(kitti_drive, tmp_path):
    drive = _grey_drive(kitti_drive, tmp_path)
    out = tmp_path / "grey.mcap"
    r = run_cli("kitti2bag", str(drive), str(out), "--camera", "0")
    assert r.returncode == 0, r.stderr
    frames = list(read_frames(out))
    assert len(frames) == 3 and all(f.encoding == "mono8" and f.frame_id == "camera_gray_left" for f in frames)
    assert frames[0].image.shape == (125, 414, 3)
    assert np.array_equal(frames[0].image[..., 0], frames[0].image[..., 2])
    assert frames[1].stamp_ns - frames[0].stamp_ns == 100_000_000
    assert frames[0].stamp_ns == 1317042145_123456789         # 2011-09-26 13:02:25.123456789 UTC, exact
    K = _fx_fy_cx_cy(read_camera_info(out, TRUTH_TOPIC))
    # Resized with the image by the pixel-centre rule (Camera.scaled), as cv2.resize maps pixels.
    np.testing.assert_allclose(K, [721.5377 * 414 / 1242, 721.5377 * 125 / 375, (609.5593 + 0.5) * 414 / 1242 - 0.5,
                                   (172.8540 + 0.5) * 125 / 375 - 0.5])


def test_bad_kitti_folders_give_one_clear_line(kitti_drive, tmp_path):
    empty = tmp_path / "2011_09_26" / "2011_09_26_drive_0002_sync"
    (empty / "image_02" / "data").mkdir(parents=True)
    no_calib = tmp_path / "nocalib" / "drive"
    (no_calib / "image_02" / "data").mkdir(parents=True)
    shutil.copy(kitti_drive / "image_02" / "data" / "0000000000.png", no_calib / "image_02" / "data")
    cases = [((str(empty), str(tmp_path / "a.mcap")), "no images"),
             ((str(no_calib), str(tmp_path / "b.mcap")), "calib_cam_to_cam.txt"),
             ((str(kitti_drive), str(tmp_path / "c.mcap"), "--camera", "3"), "no images"),
             ((str(tmp_path / "missing"), str(tmp_path / "d.mcap")), "not found")]
    for args, words in cases:
        r = run_cli("kitti2bag", *args)
        assert r.returncode == 2 and words in r.stderr, (args, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert not Path(args[1]).exists()
    bad_calib = _grey_drive(kitti_drive, tmp_path / "badcalib", 1, calib_text="P_rect_00: 1 2 3\n")
    with pytest.raises(UserError, match="P_rect_00"):
        kitti.load_drive(bad_calib, camera=0)


def test_calib_in_drive_folder_and_timestamps_round_trip(tmp_path):
    drive = tmp_path / "flat"
    (drive / "image_02" / "data").mkdir(parents=True)
    cv2.imwrite(str(drive / "image_02" / "data" / "0000000000.png"), np.zeros((20, 30, 3), np.uint8))
    K = np.array([[25.0, 0, 14.5], [0, 24.0, 9.5], [0, 0, 1]])
    kitti.write_calib(drive / "calib_cam_to_cam.txt", K, (30, 20), camera=2)
    d = kitti.load_drive(drive, 2)
    np.testing.assert_allclose(d.K, K)
    stamps = np.array([1317042145_964389445, 1317042146_068000000], np.int64)
    kitti.write_timestamps(tmp_path / "t.txt", stamps)
    np.testing.assert_array_equal(kitti.read_timestamps(tmp_path / "t.txt"), stamps)


ODOMETRY_P = {0: "7.188560e+02 0 6.071928e+02 0 0 7.188560e+02 1.852157e+02 0 0 0 1 0",
              2: "7.188560e+02 0 6.071928e+02 4.538225e+01 0 7.188560e+02 1.852157e+02 -1.130887e-01 0 0 1 "
                 "3.779761e-03"}


def _odometry_sequence(root: Path, n: int = 4, times: str | None = None) -> Path:
    """A KITTI odometry sequence folder (sequences/07): grey image_0, colour image_2 (1241x376 like KITTI's, n
    frames of noise), calib.txt with P0..P3 and Tr, times.txt."""
    seq = root / "sequences" / "07"
    rng = np.random.default_rng(0)
    for cam, shape in ((0, (376, 1241)), (2, (376, 1241, 3))):
        (seq / f"image_{cam}").mkdir(parents=True)
        for i in range(n):
            cv2.imwrite(str(seq / f"image_{cam}" / f"{i:06d}.png"), rng.integers(0, 255, shape, np.uint8))
    lines = [f"P{c}: {ODOMETRY_P[min(c // 2 * 2, 2)]}" for c in range(4)] + ["Tr: " + " ".join(["0"] * 12)]
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    (seq / "times.txt").write_text(times if times is not None else
                                   "".join(f"{0.103638 * i:.6e}\n" for i in range(n)))
    return seq


def test_odometry_sequence_converts_with_its_times_and_a_given_nominal(tmp_path):
    """The held-back real turn is KITTI odometry (image_0, calib.txt, times.txt): it converts as it is, grey, with
    P0 as the truth, its own times, and the starting K given on the command line."""
    seq = _odometry_sequence(tmp_path)
    out = tmp_path / "odo.mcap"
    r = run_cli("kitti2bag", str(seq), str(out), "--camera", "0", "--nominal-k", "790", "790", "590", "190")
    assert r.returncode == 0, r.stderr
    frames = list(read_frames(out))
    assert len(frames) == 4 and all(f.encoding == "mono8" and f.image.shape == (376, 1241, 3) for f in frames)
    np.testing.assert_array_equal(np.diff([f.stamp_ns for f in frames]), [103_638_000] * 3)
    np.testing.assert_allclose(_fx_fy_cx_cy(read_camera_info(out, TRUTH_TOPIC)), [718.856, 718.856, 607.1928,
                                                                                 185.2157])
    nominal = read_camera_info(out, INFO_TOPIC)
    assert _fx_fy_cx_cy(nominal) == [790, 790, 590, 190] and (nominal["width"], nominal["height"]) == (1241, 376)
    d = kitti.load_drive(seq, 2)
    assert d.colour and len(d) == 4 and d.K[0, 2] == pytest.approx(607.1928)


def test_bad_odometry_sequences_give_one_clear_line(tmp_path):
    cases = [(_odometry_sequence(tmp_path / "a", times="0.0\n0.1\n"), {}, "2 times for 4 images"),
             (_odometry_sequence(tmp_path / "b", times="0.0\n0.2\n0.1\n0.3\n"), {}, "do not increase"),
             (_odometry_sequence(tmp_path / "c", times="0.0\nnoon\n"), {}, "not a finite time"),
             (_odometry_sequence(tmp_path / "d"), {"raw": True}, "only rectified"),
             (_odometry_sequence(tmp_path / "e"), {"camera": 1}, "cameras present: image_0, image_2")]
    for seq, kwargs, words in cases:
        with pytest.raises(UserError, match=words):
            kitti.load_drive(seq, **{"camera": 0, **kwargs})
    out = tmp_path / "x.mcap"
    r = run_cli("kitti2bag", str(tmp_path / "e" / "sequences" / "07"), str(out),
                "--camera", "0", "--nominal-k", "0", "700", "600", "180")
    assert r.returncode == 2 and "positive focal" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1 and not out.exists()


def test_splits_shipped_and_by_path(tmp_path):
    train, val, test = (kitti.load_split("eigen_zhou", "train"), kitti.load_split("eigen_zhou", "val"),
                        kitti.load_split("eigen", "test"))
    assert (len(train), len(val), len(test)) == (39810, 4424, 697)
    e = test[0]
    assert (e.folder, e.frame, e.side, e.camera) == ("2011_09_26/2011_09_26_drive_0002_sync", 69, "l", 2)
    assert e.image_path("/kitti") == Path("/kitti/2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png")
    f = tmp_path / "mine.txt"
    f.write_text("2011_09_26/2011_09_26_drive_0022_sync 473 r\n\n2011_09_29/2011_09_29_drive_0026_sync 1 l\n")
    mine = kitti.load_split(f)
    assert [(s.frame, s.camera) for s in mine] == [(473, 3), (1, 2)]
    f.write_text("2011_09_26/x 12 left\n")
    with pytest.raises(UserError, match="mine.txt:1"):
        kitti.load_split(f)
    with pytest.raises(UserError, match="no split"):
        kitti.load_split("eigen_zhou", "nope")
