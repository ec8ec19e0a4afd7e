"""The training loop: batches -> SelfCalModel loss -> Adam (+ StepLR), with DDP, AMP, checkpoints and resume."""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from selfcal_ros.core.model import SelfCalModel
from selfcal_ros.data.datasets import TripletDataset
from selfcal_ros.train.ddp import DistContext, broadcast_buffers, mean_across_ranks
from selfcal_ros.train.progress import TrainLog
from selfcal_ros.train.sampler import ResumableSampler
from selfcal_ros.train.supervision import depth_supervision_loss
from selfcal_ros.train.state import link_latest, restore_rng, restore_training_state, save_training_checkpoint

FREEZABLE = ("depth", "pose")


@dataclass
class LoopConfig:
    steps: int
    batch: int = 4
    lr: float = 1e-4
    lr_intrinsics: float = 1e-2
    lr_step_epochs: int = 15      # StepLR: Monodepth2 decays by 10x after 15 epochs
    lr_gamma: float = 0.1
    seed: int = 0
    num_workers: int = 0
    checkpoint_every: int = 0     # 0: only the final checkpoint
    amp: bool = False
    tensorboard: bool = False
    progress: bool = True
    log_every: int = 10
    image_every: int = 100
    freeze: tuple[str, ...] = ()  # "depth" (its output is fed in, no gradient) and/or "pose"
    gt_depth: bool = False        # feed the dataset's true depth instead of the depth net (synthetic checks)
    gt_pose: bool = False         # and the true relative poses instead of the pose net (needs gt_depth)
    depth_supervision: float = 0.0  # weight of the scale-free depth loss against the true depth (synthetic only)
    intrinsics_warmup: int = 0    # K held for the first N steps: random depth would drag it anywhere
    bundle_every: int = 0         # > 0: every N steps (and at the last) K is anchored to a bundle adjustment
    max_wall_s: float = 0.0       # > 0: stop (and save) after this much wall time, even before `steps`
    half_model: bool = False      # final model.pt in fp16
    run: dict = field(default_factory=dict)  # plain-data description of the run, stored in checkpoints


@dataclass
class TrainResult:
    steps: int
    wall_s: float
    losses: dict[str, float]
    camera: dict[str, float]
    model_path: Path | None
    history: list[dict] = field(default_factory=list)  # per logged step: step, loss, fx..cy


class Trainer:
    """Runs `cfg.steps` optimiser steps of `model` on `dataset`, resuming from `resume` (a training state)."""

    def __init__(self, model: SelfCalModel, dataset: TripletDataset, cfg: LoopConfig, ctx: DistContext,
                 out: Path, resume: dict | None = None):
        self.model, self.dataset, self.cfg, self.ctx, self.out = model.to(ctx.device), dataset, cfg, ctx, out
        freeze = set(cfg.freeze) | ({"depth"} if cfg.gt_depth else set()) | ({"pose"} if cfg.gt_pose else set())
        for name in freeze:
            getattr(model, f"{name}_net").requires_grad_(False)
        self.frozen = freeze
        self.optimizer = torch.optim.Adam(model.parameter_groups(cfg.lr, cfg.lr_intrinsics))
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, cfg.lr_step_epochs, cfg.lr_gamma)
        self.amp = cfg.amp and ctx.device.type == "cuda"
        if cfg.amp and not self.amp:
            warnings.warn("--amp needs CUDA; training in fp32 on the CPU", stacklevel=2)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        self.sampler = ResumableSampler(dataset, ctx.world_size, ctx.rank, seed=cfg.seed)
        self.steps_per_epoch = len(self.sampler) // cfg.batch
        self.loader = DataLoader(dataset, batch_size=cfg.batch, sampler=self.sampler, drop_last=True,
                                 num_workers=cfg.num_workers, pin_memory=ctx.device.type == "cuda",
                                 generator=torch.Generator().manual_seed(cfg.seed))
        self.step = 0
        self.rng_state = None
        if resume is not None:
            self.step = restore_training_state(resume, self.optimizer, self.scheduler, self.scaler)
            self.rng_state = resume["rng"]
        self.net = model
        if ctx.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.net = DDP(model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)

    # -- one step ------------------------------------------------------------------------------------------
    def train_step(self, batch: dict) -> tuple[dict[str, float], dict]:
        """One optimiser step on batch {"frames": (B, 3, 3, H, W), "depth": (B, 1, H, W) optional}."""
        frames = batch["frames"].to(self.ctx.device, non_blocking=True)
        self.model.train()
        for name in self.frozen:  # frozen nets keep their BatchNorm statistics
            getattr(self.model, f"{name}_net").eval()
        depth = pose = None
        if self.cfg.gt_depth:
            depth, ratio = self._true_depth_at_net_scale(batch["depth"].to(self.ctx.device), frames[:, 1])
            if self.cfg.gt_pose:
                T = batch["pose"].to(self.ctx.device).clone()
                T[:, :, :3, 3] *= ratio.view(-1, 1, 1)  # translations in the same units as the depth
                pose = {-1: T[:, 0], 1: T[:, 1]}
        elif "depth" in self.frozen:
            with torch.no_grad():
                depth = self.model.predict_depth(frames[:, 1])
        with torch.autocast(device_type="cuda", dtype=torch.float16, enabled=self.amp):
            losses, outputs = self.net(frames, depth=depth, pose=pose)
            if self.cfg.depth_supervision > 0 and depth is None:
                sup = depth_supervision_loss(outputs, batch["depth"].to(self.ctx.device), self.model.config.scales)
                losses = {**losses, "depth_sup": sup, "loss": losses["loss"] + self.cfg.depth_supervision * sup}
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(losses["loss"]).backward()
        if self.step < self.cfg.intrinsics_warmup:
            for p in self.model.intrinsics.parameters():
                p.grad = None  # Adam skips parameters without a gradient: K and its moments stay put
        self.scaler.step(self.optimizer)
        self.scaler.update()
        return {k: float(v.detach()) for k, v in losses.items()}, outputs

    def _true_depth_at_net_scale(self, gt: torch.Tensor, tgt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """gt (B, 1, H, W) metres -> (the same shape at the depth net's own scale, the (B,) ratio used).

        Monocular training leaves depth up to scale and the pose net has learned translations in the depth net's
        units; feeding metric depth would make every translation wrong by that factor."""
        with torch.no_grad():
            pred = self.model.predict_depth(tgt)
        ratio = pred.flatten(1).median(dim=1).values / gt.flatten(1).median(dim=1).values
        return gt * ratio.view(-1, 1, 1, 1), ratio

    # -- the run -------------------------------------------------------------------------------------------
    def fit(self) -> TrainResult:
        cfg, ctx = self.cfg, self.ctx
        if self.steps_per_epoch < 1:
            raise RuntimeError("dataset smaller than one batch per rank")  # the CLI checks this earlier
        log = TrainLog(self.out, cfg.steps, self.step, ctx.is_main, cfg.tensorboard, cfg.progress)
        if self.rng_state is not None:
            restore_rng(self.rng_state)
        t0 = time.perf_counter()
        losses: dict[str, float] = {}
        history: list[dict] = []
        try:
            while self.step < cfg.steps:
                epoch, pos = divmod(self.step, self.steps_per_epoch)
                self.sampler.set_position(epoch, pos * cfg.batch)
                self.dataset.set_epoch(epoch)
                for batch in self.loader:
                    losses, outputs = self.train_step(batch)
                    self.step += 1
                    if cfg.bundle_every and (self.step % cfg.bundle_every == 0 or self.step == cfg.steps):
                        self._anchor(log)
                    if self.step % self.steps_per_epoch == 0:
                        self.scheduler.step()
                    self._report(log, losses, outputs, batch, history)
                    if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0 and self.step < cfg.steps:
                        self.save_checkpoint()
                    if self.step >= cfg.steps or self._out_of_time(t0):
                        break
                if self._out_of_time(t0):
                    break
            broadcast_buffers(self.model, ctx)
            model_path = self.save_final()
        finally:
            log.close()
        return TrainResult(self.step, time.perf_counter() - t0, losses, self.model.camera().as_dict(),
                           model_path, history)

    def _anchor(self, log: TrainLog) -> None:
        """K anchored to the window bundle adjustment (train/bundle_anchor.py); every rank computes the same result."""
        from selfcal_ros.train.bundle_anchor import bundle_anchor

        a = bundle_anchor(self.model, self.dataset)
        if a is None:
            log.write(f"step {self.step}: bundle anchor skipped (no clip of 3 frames)")
            return
        sd = ", ".join(f"{k} {v:.2f} px" for k, v in a.std.items())
        log.write(f"step {self.step}: bundle anchor over {a.keyframes} frames: fx {a.camera.fx:.2f} "
                  f"fy {a.camera.fy:.2f} cx {a.camera.cx:.2f} cy {a.camera.cy:.2f} (1-sigma {sd}) "
                  + (f"applied to {', '.join(a.applied)}" if a.applied else f"not applied: {a.why}"))

    def _out_of_time(self, t0: float) -> bool:
        """Wall-time budget spent? Rank 0's clock decides for all, so every rank stops at the same step."""
        if self.cfg.max_wall_s <= 0:
            return False
        late = float(time.perf_counter() - t0 > self.cfg.max_wall_s)
        if self.ctx.distributed:
            late = mean_across_ranks({"late": late if self.ctx.is_main else 0.0}, self.ctx)["late"]
        return late > 0

    def _report(self, log: TrainLog, losses: dict, outputs: dict, batch: dict, history: list) -> None:
        cfg = self.cfg
        due = self.step % cfg.log_every == 0 or self.step == cfg.steps or self.step == 1
        if due:
            losses = mean_across_ranks(losses, self.ctx)  # collective: every rank takes part
        cam = self.model.camera()
        lrs = {g.get("name", str(i)): g["lr"] for i, g in enumerate(self.optimizer.param_groups)}
        log.step(self.step, losses, cam, lrs)
        if due:
            history.append({"step": self.step, **losses, **cam.as_dict()})
            log.scalars(self.step, losses, cam, lrs)
        if ("disp", 0) in outputs and (self.step % cfg.image_every == 0 or self.step == 1):
            log.images(self.step, batch["frames"][0, 1], outputs[("disp", 0)][0])

    def save_checkpoint(self) -> Path | None:
        """Rank 0 writes out/checkpoints/step_N.pt and points out/last.pt at it."""
        if not self.ctx.is_main:
            return None
        path = self.out / "checkpoints" / f"step_{self.step:07d}.pt"
        path.parent.mkdir(parents=True, exist_ok=True)
        save_training_checkpoint(path, self.model, self.optimizer, self.scheduler, self.scaler, self.step,
                                 self.cfg.run)
        link_latest(path, self.out / "last.pt")
        return path

    def save_final(self) -> Path | None:
        """The last training checkpoint (resumable) and out/model.pt (weights only, optionally fp16)."""
        if not self.ctx.is_main:
            return None
        self.save_checkpoint()
        path = self.out / "model.pt"
        self.model.save_checkpoint(path, extra={"run": self.cfg.run, "steps": self.step}, half=self.cfg.half_model)
        return path
