"""Training checkpoints: the model checkpoint plus what resuming needs to take the exact step an uninterrupted run
takes (optimizer, scheduler, grad scaler, RNG states, step count), stored in the checkpoint's `extra`."""
from __future__ import annotations

import os
from pathlib import Path

import torch

from selfcal_ros.core.model import SelfCalModel, read_checkpoint
from selfcal_ros.errors import UserError

TRAINING_KEY = "training"


def capture_rng() -> dict:
    """Global torch RNG states (CPU and every CUDA device): the loss's tie-breaking noise draws from them."""
    state = {"cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict) -> None:
    torch.set_rng_state(state["cpu"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_training_checkpoint(path: Path, model: SelfCalModel, optimizer: torch.optim.Optimizer,
                             scheduler: torch.optim.lr_scheduler.LRScheduler, scaler: torch.amp.GradScaler | None,
                             step: int, run: dict) -> None:
    """Write model + training state atomically to `path` (run: the plain-data settings of this run)."""
    training = {"step": int(step), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "scaler": scaler.state_dict() if scaler is not None and scaler.is_enabled() else None,
                "rng": capture_rng(), "run": run}
    model.save_checkpoint(path, extra={TRAINING_KEY: training})


def read_training_state(path: str | Path) -> dict:
    """The training state of a checkpoint written by `selfcal train` (UserError when it has none)."""
    extra = read_checkpoint(path).get("extra") or {}
    training = extra.get(TRAINING_KEY)
    if not isinstance(training, dict) or "optimizer" not in training:
        raise UserError(f"{path} holds a model but no training state; use --init to start from its weights")
    return training


def restore_training_state(training: dict, optimizer: torch.optim.Optimizer,
                           scheduler: torch.optim.lr_scheduler.LRScheduler, scaler: torch.amp.GradScaler | None,
                           path: str | Path = "checkpoint") -> int:
    """Load optimizer / scheduler / scaler states; returns the step count. RNG is restored by the loop itself,
    right before its first step, so nothing built in between can shift it."""
    try:
        optimizer.load_state_dict(training["optimizer"])
    except (ValueError, KeyError) as e:
        raise UserError(f"{path}: optimizer state does not fit this run (were other parts frozen? {e})") from None
    scheduler.load_state_dict(training["scheduler"])
    if scaler is not None and training.get("scaler"):
        scaler.load_state_dict(training["scaler"])
    return int(training["step"])


def link_latest(src: Path, latest: Path) -> None:
    """Point `latest` (e.g. out/last.pt) at the newest checkpoint without a second write (hard link, atomic)."""
    tmp = latest.with_name(f".{latest.name}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:  # file systems without hard links
        import shutil

        shutil.copyfile(src, tmp)
    os.replace(tmp, latest)
