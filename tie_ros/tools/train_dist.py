"""The processes of one training run: torchrun's ranks (or one process), and the data
order and random generators each epoch gives each of them."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
import torch.distributed
from torch.nn.parallel import DistributedDataParallel

CHECK_ENV = "TIE_ROS_DDP_CHECK"


class Distributed:
    """torchrun sets RANK/WORLD_SIZE; without them this is a single process.

    With TIE_ROS_DDP_CHECK=FOLDER in the environment each rank also writes
    FOLDER/rank<k>.pt at the end ({"state_dict", "samples": the training sample indices
    of each of its steps}), so a test can check that the ranks ended with the same
    weights and trained on disjoint samples."""

    def __init__(self, device: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.check_dir = os.environ.get(CHECK_ENV, "")
        self.samples: list[list[int]] = []
        if self.world > 1:
            torch.distributed.init_process_group("nccl" if device.startswith("cuda") else "gloo")
            if device.startswith("cuda"):
                torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))

    @property
    def main(self) -> bool:
        return self.rank == 0

    def wrap(self, model, ddp: bool = True):
        """The model DDP wraps; with ddp=False the model itself, rank 0's weights copied to
        every rank (as DDP does), its gradients then averaged by average_gradients."""
        if self.world == 1:
            return model
        if not ddp:
            for tensor in list(model.parameters()) + list(model.buffers()):
                torch.distributed.broadcast(tensor.data, 0)
            return model
        return DistributedDataParallel(model, find_unused_parameters=True)

    def average_gradients(self, model) -> None:
        """Each parameter's gradient averaged over the ranks (a model DDP does not wrap's
        steps); nothing in one process."""
        if self.world == 1:
            return
        for param in model.parameters():
            if param.grad is None:
                param.grad = torch.zeros_like(param)
            torch.distributed.all_reduce(param.grad)
            param.grad /= self.world

    def mean(self, value: float) -> float:
        if self.world == 1:
            return value
        tensor = torch.tensor([value], dtype=torch.float64)
        torch.distributed.all_reduce(tensor)
        return float(tensor.item()) / self.world

    def any(self, *flags: bool) -> tuple[bool, ...]:
        """Each flag True on every rank when it is on one (one all-reduce for all): a decision
        to stop an epoch early (a budget on each rank's own clock) must be the same on all
        ranks, or DDP waits forever."""
        if self.world == 1:
            return tuple(flags)
        tensor = torch.tensor([float(f) for f in flags])
        torch.distributed.all_reduce(tensor, op=torch.distributed.ReduceOp.MAX)
        return tuple(bool(v) for v in tensor.tolist())

    def record(self, indices) -> None:
        if self.check_dir:
            self.samples.append([int(k) for k in indices])

    def write_check(self, model) -> None:
        if self.check_dir:
            state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
            Path(self.check_dir).mkdir(parents=True, exist_ok=True)
            torch.save({"state_dict": state, "samples": self.samples}, Path(self.check_dir) / f"rank{self.rank}.pt")

    def device(self, device: str) -> str:
        """The run's device; under DDP on CUDA each rank's own GPU."""
        if device.startswith("cuda") and self.world > 1:
            return f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        return device

    def close(self):
        if self.world > 1:
            torch.distributed.destroy_process_group()


def epoch_generators(seed: int, epoch: int, rank: int, world: int):
    """The epoch's data order (one permutation for all ranks, each takes its own slice,
    so the ranks train on disjoint samples) and this rank's noise and pushforward
    generator. Both depend on (seed, epoch, rank) alone, so a run resumed at an epoch
    draws exactly what the uninterrupted run would have, with no state to store."""
    order_seed, *rank_seeds = np.random.SeedSequence([seed, epoch]).spawn(1 + world)
    return np.random.default_rng(order_seed), np.random.default_rng(rank_seeds[rank])
