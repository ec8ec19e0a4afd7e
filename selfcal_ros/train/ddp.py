"""torch.distributed plumbing for `selfcal train` under torchrun.

torchrun sets RANK, WORLD_SIZE, LOCAL_RANK (and MASTER_ADDR/PORT); without them we run as a single process and
never touch torch.distributed, so the same command works from one CPU to several GPUs/nodes.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from selfcal_ros.errors import UserError


@dataclass(frozen=True)
class DistContext:
    """Where this process sits in the job."""
    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str | None  # None: single process, no process group

    @property
    def is_main(self) -> bool:
        """Only rank 0 writes checkpoints, logs and the progress bar."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.backend is not None


def resolve_device(choice: str, local_rank: int = 0) -> torch.device:
    """auto|cpu|cuda -> a torch.device (cuda:LOCAL_RANK under torchrun)."""
    if choice not in ("auto", "cpu", "cuda"):
        raise UserError(f"unknown device {choice!r} (auto, cpu or cuda)")
    if choice == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda was asked for but torch sees no CUDA device")
    use_cuda = choice == "cuda" or (choice == "auto" and torch.cuda.is_available())
    return torch.device("cuda", local_rank) if use_cuda else torch.device("cpu")


def init_distributed(device_choice: str = "auto") -> DistContext:
    """Join the torchrun job if the env says there is one (nccl on CUDA, gloo on CPU); else a 1-process context."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_choice, local_rank)
    if world <= 1:
        return DistContext(0, 1, 0, device, None)
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, init_method="env://", rank=rank, world_size=world)
    return DistContext(rank, world, local_rank, device, backend)


def shutdown(ctx: DistContext) -> None:
    """Leave the process group (safe to call for a single process)."""
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


def mean_across_ranks(values: dict[str, float], ctx: DistContext) -> dict[str, float]:
    """Average scalars over ranks (for logging what the whole job sees, not only rank 0's shard)."""
    if not ctx.distributed or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64,
                     device=ctx.device if ctx.backend == "nccl" else "cpu")
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    t /= ctx.world_size
    return dict(zip(keys, t.tolist()))


def first_error_across_ranks(message: str | None, ctx: DistContext) -> str | None:
    """Agree on whether any rank hit a user error before training, so all ranks stop together (no hang)."""
    if not ctx.distributed:
        return message
    gathered: list[str | None] = [None] * ctx.world_size
    dist.all_gather_object(gathered, message)
    return next((m for m in gathered if m), None)


def parameter_checksum(module: torch.nn.Module) -> float:
    """Sum of all parameters in float64: equal across ranks iff replicas (almost surely) agree."""
    with torch.no_grad():
        return float(sum(p.detach().double().sum() for p in module.parameters()))


def broadcast_buffers(module: torch.nn.Module, ctx: DistContext) -> None:
    """Copy rank 0's buffers (BatchNorm running statistics) to every rank.

    DDP broadcasts buffers at the start of each forward, so after the last step every rank still holds the
    statistics of its own last batch; this makes the replicas identical again (what rank 0 saves is what all hold).
    """
    if not ctx.distributed:
        return
    with torch.no_grad():
        for buf in module.buffers():
            dist.broadcast(buf, src=0)
