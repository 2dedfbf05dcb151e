"""The training samples through a torch DataLoader: workers build them while the trainer steps.

A map-style :class:`SampleSet` whose item key is ``(phase, step, index, val)``: the sample is a function of the
key alone (``TrainData.sample`` draws it from ``default_rng([seed, phase, step, index])``), so which worker builds
it does not matter; :class:`StepBatchSampler` yields this rank's micro-batches of each optimiser step in the order
``Trainer.train_step`` consumes them (micro-batch ``a`` of step ``s`` on rank ``r`` holds the indices
``(a * world + r) * micro_batch + j``), and the DataLoader returns batches in that order. The batches are thus
those of the in-process path (``workers=0``), bit for bit.
"""

from __future__ import annotations

from functools import partial

import torch
from torch.utils.data import DataLoader, Dataset, Sampler, get_worker_info

from flose.training.data import TrainData, collate_batch


class SampleSet(Dataset):
    """Map-style dataset: ``(phase, step, index, val)`` -> ``TrainData.sample(phase, step, index, val)``."""

    def __init__(self, data: TrainData):
        self.data = data

    def __getitem__(self, key):
        phase, step, index, val = key
        return self.data.sample(phase, int(step), int(index), bool(val))


class StepBatchSampler(Sampler):
    """This rank's micro-batches of optimiser steps ``start .. stop - 1``: per step ``accum`` lists of
    ``micro_batch`` keys (phase, step, (a * world + rank) * micro_batch + j, False)."""

    def __init__(self, phase: str, start: int, stop: int, accum: int, micro_batch: int, world: int = 1, rank: int = 0):
        self.phase, self.start, self.stop = phase, int(start), int(stop)
        self.accum, self.mb, self.world, self.rank = int(accum), int(micro_batch), int(world), int(rank)

    def __iter__(self):
        for step in range(self.start, self.stop):
            for a in range(self.accum):
                first = (a * self.world + self.rank) * self.mb
                yield [(self.phase, step, i, False) for i in range(first, first + self.mb)]

    def __len__(self) -> int:
        return max(0, self.stop - self.start) * self.accum


def _worker_init(_worker_id: int) -> None:
    info = get_worker_info()
    info.dataset.data.forget_handles()  # this process's own memory maps and ray-casting scenes
    torch.set_num_threads(1)


def make_loader(data: TrainData, sampler: StepBatchSampler, workers: int, prefetch_factor: int = 2,
                persistent_workers: bool = True, pin_memory: bool = False) -> DataLoader:
    """DataLoader over ``sampler``'s micro-batches, each collated on CPU (:func:`collate_batch`); ``workers`` >= 1
    processes (fork), ``prefetch_factor`` batches in flight per worker."""
    if workers < 1:
        raise ValueError("make_loader needs workers >= 1 (workers = 0: TrainData.batch in the trainer's process)")
    return DataLoader(SampleSet(data), batch_sampler=sampler, num_workers=workers,
                      collate_fn=partial(collate_batch, feat_dim=data.cfg.feat_dim), prefetch_factor=prefetch_factor,
                      persistent_workers=persistent_workers, pin_memory=pin_memory, worker_init_fn=_worker_init)
