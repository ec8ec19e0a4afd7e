"""`selfcal train`: the loss falls, K recovers from a wrong start, resume is exact, bad input stops before step 1."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from selfcal_ros.cli import build_parser, main
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.model import ModelConfig, SelfCalModel
from selfcal_ros.train.ddp import init_distributed
from selfcal_ros.train.loop import Trainer
from selfcal_ros.train.setup import build
from train_helpers import H, W, light_cli_args, tiny_checkpoint  # noqa: F401  (fixture)

torch.set_num_threads(2)
TINY = ["--motions", "turns", "--seeds", "0", "--frames", "8", "--width", str(W), "--height", str(H),
        "--batch", "2", "--scales", "0", "--device", "cpu", "--no-progress", *light_cli_args()]


def _build(*argv: str):
    args = build_parser().parse_args(["train", *argv])
    return build(args, init_distributed("cpu"))


def _batch_loss(model: SelfCalModel, frames: torch.Tensor) -> float:
    torch.manual_seed(123)  # the same tie-breaking noise for both measurements
    with torch.no_grad():
        return float(model(frames)[0]["loss"])


def test_a_few_steps_lower_the_loss(tmp_path):
    model, dataset, cfg, resume, out = _build(*TINY, "--frames", "5", "--batch", "3", "--steps", "4", "--no-augment",
                                              "--out", str(tmp_path))
    frames = torch.stack([dataset[i]["frames"] for i in range(len(dataset))])
    model.train()
    before = _batch_loss(model, frames)
    Trainer(model, dataset, cfg, init_distributed("cpu"), out, resume).fit()
    model.train()
    after = _batch_loss(model, frames)
    assert after < 0.95 * before, (before, after)


def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    common = [*TINY, "--nominal-error", "0.05"]  # K moves too, so its optimiser state must resume as well
    assert main(["train", *common, "--steps", "4", "--out", str(straight)]) == 0
    assert main(["train", *common, "--steps", "2", "--out", str(split), "--checkpoint-every", "1",
                 "--tensorboard"]) == 0
    assert (split / "checkpoints" / "step_0000001.pt").is_file()
    assert list((split / "tensorboard").glob("events.out.tfevents.*"))
    assert main(["train", *common, "--steps", "4", "--out", str(split), "--resume", str(split / "last.pt")]) == 0
    a = torch.load(straight / "model.pt", weights_only=True)["state_dict"]
    b = torch.load(split / "model.pt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"resumed run differs in {k}"
    # 3 triplets-per-epoch pairs of 2: step 4 is in epoch 2, so the resume crossed an epoch boundary too.
    assert torch.load(split / "last.pt", weights_only=True)["extra"]["training"]["step"] == 4


@pytest.mark.parametrize("case", ["split", "image", "architecture", "output", "resume_model_only"])
def test_bad_input_is_one_clear_error_before_training(tmp_path, case, tiny_checkpoint, capsys):
    argv = ["train", "--steps", "1", "--out", str(tmp_path / "out"), "--no-progress"]
    if case == "split":
        argv += ["--data", "kitti", "--kitti-root", str(tmp_path), "--split", str(tmp_path / "missing.txt")]
        expect = "split file not found"
    elif case == "image":
        drive = tmp_path / "root" / "2011_09_26" / "2011_09_26_drive_0001_sync" / "image_02" / "data"
        drive.mkdir(parents=True)
        split = tmp_path / "split.txt"
        split.write_text("2011_09_26/2011_09_26_drive_0001_sync 5 l\n")
        argv += ["--data", "kitti", "--kitti-root", str(tmp_path / "root"), "--split", str(split)]
        expect = "missing image"
    elif case == "architecture":  # the checkpoint is 128x64: ask for 320x96
        argv += [*TINY[:6], "--width", "320", "--height", "96", "--init", str(tiny_checkpoint)]
        expect = "does not match"
    elif case == "output":
        blocker = tmp_path / "file"
        blocker.write_text("")
        argv[argv.index("--out") + 1] = str(blocker / "out")
        expect = "cannot write to the output folder"
    else:
        argv += [*TINY, "--resume", str(tiny_checkpoint)]
        expect = "no training state"
    t0 = time.perf_counter()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0], err
    assert not (tmp_path / "out" / "model.pt").exists()
    assert time.perf_counter() - t0 < 60


def test_flip_is_off_while_cx_is_learned_and_on_when_k_is_fixed(tmp_path):
    _, learned, *_ = _build(*TINY, "--steps", "1", "--out", str(tmp_path / "a"))
    assert learned.augment is not None and not learned.augment.flip
    # A central principal point: with K fixed a mirrored image keeps its geometry.
    _, fixed, *_ = _build(*TINY, "--steps", "1", "--out", str(tmp_path / "b"), "--fixed-intrinsics",
                          "--nominal", f"100,100,{(W - 1) / 2},{(H - 1) / 2}")
    assert fixed.augment.flip


def test_kitti_split_triplets_and_calibrated_k(tmp_path, kitti_drive):
    from selfcal_ros.data.datasets import TripletDataset
    from selfcal_ros.train.kitti_source import kitti_clips

    root = kitti_drive.parents[1]
    split = tmp_path / "split.txt"
    split.write_text("".join(f"2011_09_26/{kitti_drive.name} {i} l\n" for i in (1, 10, 76)))
    clips = kitti_clips(root, split)
    ds = TripletDataset(clips, 320, 96)
    assert len(ds) == 3 and ds[0]["frames"].shape == (3, 3, 96, 320)
    cam = ds.nominal_camera()
    assert cam.fx == pytest.approx(721.5377 * 320 / 1242, rel=1e-6)
    split.write_text(f"2011_09_26/{kitti_drive.name} 77 l\n")  # frame 78 does not exist
    with pytest.raises(Exception, match="missing image"):
        kitti_clips(root, split)


def test_kitti_images_resized_after_rectification_carry_a_rescaled_k(tmp_path, kitti_drive):
    """Images smaller than the calibration's S_rect: the clip's K follows them by the pixel-centre rule."""
    import shutil

    import cv2

    from selfcal_ros.train.kitti_source import kitti_clips

    date = tmp_path / "2011_09_26"
    out = date / kitti_drive.name / "image_02" / "data"
    out.mkdir(parents=True)
    shutil.copy(kitti_drive.parent / "calib_cam_to_cam.txt", date)
    for i in range(3):
        img = cv2.imread(str(kitti_drive / "image_02" / "data" / f"{i:010d}.png"))
        cv2.imwrite(str(out / f"{i:010d}.png"), cv2.resize(img, (621, 188), interpolation=cv2.INTER_AREA))
    split = tmp_path / "split.txt"
    split.write_text(f"2011_09_26/{kitti_drive.name} 1 l\n")
    cam = kitti_clips(tmp_path, split)[0].camera
    full = PinholeCamera(1242, 375, 721.5377, 721.5377, 609.5593, 172.8540)
    assert (cam.width, cam.height) == (621, 188)
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [full.scaled(621, 188).fx, full.scaled(621, 188).fy,
                               (609.5593 + 0.5) / 2 - 0.5, (172.8540 + 0.5) * 188 / 375 - 0.5], rtol=1e-9)


def test_synthetic_and_real_frames_train_together(tmp_path, kitti_drive):
    """--data synthetic,kitti: the real triplets come --real-repeat times over, depth supervision reaches only the
    synthetic ones (a real triplet's depth is zeros and left out of the loss), and one training step runs on the
    mix. A mix of two cameras is refused."""
    from selfcal_ros.train.supervision import scale_invariant_log_error

    split = tmp_path / "split.txt"
    split.write_text("".join(f"2011_09_26/{kitti_drive.name} {i} l\n" for i in (1, 2)))
    # the synthetic K at this size is KITTI's scaled (the generator's default), so the two sources agree
    mix = ["--data", "synthetic,kitti", "--kitti-root", str(kitti_drive.parents[1]), "--split", str(split),
           "--real-repeat", "3", "--depth-supervision", "1", "--motions", "turns", "--seeds", "0", "--frames", "4",
           "--width", "320", "--height", "96", "--batch", "2", "--scales", "0", "--device", "cpu", "--no-progress",
           *light_cli_args()]
    model, ds, cfg, _, _ = _build(*mix, "--steps", "1", "--out", str(tmp_path / "mix"))
    names = [ds.clips[c].name for c, _ in ds.items]
    assert names.count(f"2011_09_26/{kitti_drive.name}/image_02") == 6 and len(names) == 2 + 6
    real = next(i for i, n in enumerate(names) if n.startswith("2011"))
    assert float(ds[real]["depth"].abs().max()) == 0 and float(ds[0]["depth"].min()) > 0
    pred = torch.rand(2, 1, 8, 8) + 1
    gt = torch.stack([torch.zeros(1, 8, 8), 2 * pred[1]])       # real (none), synthetic (exactly 2x the prediction)
    assert float(scale_invariant_log_error(pred, gt)) == pytest.approx(0, abs=1e-3)
    assert float(scale_invariant_log_error(pred, gt.roll(1, dims=3))) > 0.01
    assert float(scale_invariant_log_error(pred, torch.zeros_like(gt))) == 0
    trainer = Trainer(model, ds, cfg, init_distributed("cpu"), tmp_path / "mix")
    losses, _ = trainer.train_step(torch.utils.data.default_collate([ds[real], ds[0]]))
    assert np.isfinite(losses["loss"]) and losses["depth_sup"] > 0
    with pytest.raises(Exception, match="one K is trained"):
        _build(*mix, "--nominal-error", "0.1", "--steps", "1", "--out", str(tmp_path / "two"))
    with pytest.raises(Exception, match="comma list"):
        _build(*mix, "--data", "synthetic,synthetic", "--steps", "1", "--out", str(tmp_path / "bad"))


def test_bag_clips_carry_nominal_and_true_k(tmp_path):
    from selfcal_ros.data import bags
    from selfcal_ros.data.synthetic import generate
    from selfcal_ros.train.sources import bag_clips

    seq = generate("turns", frames=5, seed=3, width=W, height=H, nominal_error=0.1)
    path = tmp_path / "seq.mcap"
    bags.write_sequence_bag(path, zip(seq.stamps, seq.images), seq.camera_info(True), seq.camera_info(False))
    (clip,) = bag_clips([path], W, H)
    assert clip.centers == [1, 2, 3]
    assert np.allclose(clip.camera.K, seq.K_nominal) and np.allclose(clip.truth.K, seq.K)
    assert np.array_equal(clip.image(2, W, H), seq.images[2])


def _train_from_15_percent_wrong(tmp_path, *flags: str, frames: int = 12) -> tuple[float, float, float]:
    """`selfcal train --init <bundled>` with K 15 % too long on synthetic `turns` it never saw -> (fx error
    before, after, learned cy error px)."""
    from selfcal_ros.core.cameras.pinhole import PinholeCamera
    from selfcal_ros.core.model import read_checkpoint
    from selfcal_ros.data.synthetic import default_K
    from selfcal_ros.train import default_model_path

    bundled = default_model_path()
    if not bundled.is_file():
        pytest.skip(f"bundled model not built yet: {bundled}")
    w, h = read_checkpoint(bundled)["config"]["width"], read_checkpoint(bundled)["config"]["height"]
    truth = PinholeCamera.from_K(default_K(w, h), w, h)
    start = PinholeCamera(w, h, truth.fx * 1.15, truth.fy * 1.15, truth.cx, truth.cy)
    out = tmp_path / "ft"
    argv = ["train", "--init", str(bundled), "--motions", "turns", "--seeds", "2000", "--frames", str(frames),
            "--batch", "2", "--steps", "25", *flags, "--nominal", f"{start.fx},{start.fy},{start.cx},{start.cy}",
            "--device", "cpu", "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    learned = SelfCalModel.load_checkpoint(out / "model.pt").camera()
    return abs(start.fx - truth.fx) / truth.fx, abs(learned.fx - truth.fx) / truth.fx, learned.cy - truth.cy


def test_fx_error_at_least_halves_from_a_15_percent_wrong_start(tmp_path):
    """Self-supervised (no ground truth): the photometric training with K anchored to the window bundle
    adjustment (--bundle-every: the online geometric back-end over the clip's 30 frames at 320x96). Measured: fx
    +15 % -> +4.5 % in 25 CPU steps (~19 s; the per-triplet bundle it replaced: +2.1 % in ~60 s). Without the
    anchor, the free pose net absorbs the focal error (15 % -> 13.5 % in 40 steps)."""
    before, after, _ = _train_from_15_percent_wrong(tmp_path, "--bundle-every", "25", frames=30)
    assert after <= 0.5 * before, f"fx error {100 * before:.1f} % -> {100 * after:.1f} %"


def test_photometric_gradient_reaches_the_intrinsics_with_true_depth_and_pose(tmp_path):
    """Depth and pose held at the generator's truth (rescaled to the nets' units), no anchor: the photometric
    gradient alone must deliver the focal length to the IntrinsicNet (DESIGN.md: depth and pose errors dominate)."""
    before, after, _ = _train_from_15_percent_wrong(tmp_path, "--gt-depth", "--gt-pose", "--lr-intrinsics", "3e-2")
    assert after <= 0.5 * before, f"fx error {100 * before:.1f} % -> {100 * after:.1f} %"
