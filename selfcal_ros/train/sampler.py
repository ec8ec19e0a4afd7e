"""A DistributedSampler that can start mid-epoch, so a resumed run sees the batches an uninterrupted one would."""
from __future__ import annotations

from typing import Iterator

from torch.utils.data import DistributedSampler


class ResumableSampler(DistributedSampler):
    """DistributedSampler (shuffled by seed + epoch, a private generator) with a `skip` of leading samples.

    Used with a single process too (num_replicas=1), so the order is the same function of (seed, epoch)
    whether or not the job is distributed.
    """

    def __init__(self, dataset, num_replicas: int = 1, rank: int = 0, seed: int = 0, shuffle: bool = True):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=True)
        self.skip = 0

    def set_position(self, epoch: int, skip: int) -> None:
        """Call before every epoch: its order, and how many of this rank's first samples to skip (0 unless resumed)."""
        self.set_epoch(epoch)
        self.skip = skip

    def __iter__(self) -> Iterator[int]:
        return iter(list(super().__iter__())[self.skip:])

    def __len__(self) -> int:
        return self.num_samples - self.skip
