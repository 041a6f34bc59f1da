"""The training data order: :class:`GlobalBatchSampler`, seeded global batches split over the
data-parallel ranks, and :func:`pair_units` (mirrored pairs kept in one batch).

The order of epoch ``e`` is a permutation drawn from ``seed`` and ``e`` alone, so a run resumed
inside an epoch (``start``) sees the batches the uninterrupted run would have seen.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler


def pair_units(groups: np.ndarray) -> list[list[int]]:
    """Item indices in units of two: the two members of each mirrored-pair group
    (``groups (n,)`` int, -1 none; a group of other than two members counts as singles), then
    the singles two by two in index order, an odd one out last and alone."""
    groups = np.asarray(groups)
    members: dict[int, list[int]] = {}
    for i, g in enumerate(groups.tolist()):
        if g >= 0:
            members.setdefault(g, []).append(i)
    pairs = sorted(m for m in members.values() if len(m) == 2)
    paired = {i for m in pairs for i in m}
    singles = [i for i in range(len(groups)) if i not in paired]
    return pairs + [singles[k : k + 2] for k in range(0, len(singles), 2)]


class GlobalBatchSampler(Sampler[list[int]]):
    """Global batches of a seeded per-epoch permutation; rank r takes the contiguous slice
    ``[r * B / W, (r + 1) * B / W)`` of each. Drops the last incomplete batch. Starts at
    batch ``start`` (resume inside an epoch).

    With ``groups (n,)`` (each item's mirrored-pair group, -1 none) the permutation is over
    ``pair_units``, so both members of a pair land in the same rank's batch (the mirror
    loss compares them); needs an even per-rank batch."""

    def __init__(
        self,
        n: int,
        global_batch: int,
        rank: int,
        world: int,
        seed: int,
        epoch: int,
        start: int,
        groups: np.ndarray | None = None,
    ) -> None:
        if global_batch % world:
            raise ValueError(f"batch size {global_batch} is not divisible by {world} processes")
        if n < global_batch:
            raise ValueError(f"{n} training windows are fewer than one batch of {global_batch}")
        self.n, self.bg, self.rank, self.world = n, global_batch, rank, world
        self.seed, self.epoch, self.start = seed, epoch, start
        self.local = global_batch // world
        self.units = None
        if groups is not None:
            if len(groups) != n:
                raise ValueError(f"groups has {len(groups)} entries for {n} items")
            if self.local % 2:
                raise ValueError(
                    f"pairing mirrored trials needs an even batch per process; got "
                    f"{self.local} (batch size {global_batch} over {world} processes)"
                )
            self.units = pair_units(groups)

    def batches_per_epoch(self) -> int:
        return self.n // self.bg

    def __len__(self) -> int:
        return max(0, self.batches_per_epoch() - self.start)

    def __iter__(self) -> Iterator[list[int]]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        if self.units is None:
            perm = torch.randperm(self.n, generator=g)
        else:  # whole units; an odd one out stays last, so no unit straddles a batch
            full = [u for u in self.units if len(u) == 2]
            odd = [u for u in self.units if len(u) != 2]
            order = torch.randperm(len(full), generator=g).tolist()
            perm = torch.tensor([i for k in order for i in full[k]] + [i for u in odd for i in u])
        for b in range(self.start, self.batches_per_epoch()):
            idx = perm[b * self.bg : (b + 1) * self.bg]
            yield idx[self.rank * self.local : (self.rank + 1) * self.local].tolist()
