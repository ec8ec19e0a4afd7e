"""What a training run reports: TensorBoard scalars and images, and the progress bar. Rank 0 only."""
from __future__ import annotations

from pathlib import Path

import torch

from selfcal_ros.core.cameras.pinhole import PinholeCamera


class TrainLog:
    """TensorBoard (optional) + tqdm bar. Every method is a no-op on ranks other than 0."""

    def __init__(self, out: Path, total_steps: int, start_step: int, enabled: bool, tensorboard: bool,
                 progress: bool = True):
        self.enabled = enabled
        self.writer = None
        self.bar = None
        if not enabled:
            return
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(log_dir=str(out / "tensorboard"))
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total_steps, initial=start_step, desc="train", unit="step", dynamic_ncols=True)

    def step(self, step: int, losses: dict[str, float], cam: PinholeCamera, lrs: dict[str, float]) -> None:
        """After each optimiser step: advance the bar; scalars go to TensorBoard (the caller decides how often)."""
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(step - self.bar.n)
            self.bar.set_postfix(loss=f"{losses['loss']:.4f}", fx=f"{cam.fx:.1f}", fy=f"{cam.fy:.1f}",
                                 cx=f"{cam.cx:.1f}", cy=f"{cam.cy:.1f}", refresh=False)

    def scalars(self, step: int, losses: dict[str, float], cam: PinholeCamera, lrs: dict[str, float]) -> None:
        if self.writer is None:
            return
        for k, v in losses.items():
            self.writer.add_scalar(f"loss/{k}", v, step)
        for k, v in cam.as_dict().items():
            self.writer.add_scalar(f"intrinsics/{k}", v, step)
        for k, v in lrs.items():
            self.writer.add_scalar(f"lr/{k}", v, step)

    def images(self, step: int, target: torch.Tensor, disp: torch.Tensor) -> None:
        """target (3, H, W) in [0, 1], disp (1, H, W): the first sample of the batch, disparity min-max normalised."""
        if self.writer is None:
            return
        d = disp.detach().float().cpu()
        d = (d - d.min()) / (d.max() - d.min()).clamp(min=1e-8)
        self.writer.add_image("image/target", target.detach().float().cpu().clamp(0, 1), step)
        self.writer.add_image("image/disp", d, step)

    def write(self, text: str) -> None:
        """A line that does not break the bar."""
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.writer is not None:
            self.writer.close()
