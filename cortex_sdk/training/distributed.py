"""Data-parallel training under ``torchrun``: process group, device, rank-0 writing, launching.

Under ``torchrun --nproc-per-node N`` every process reads ``RANK``,
``WORLD_SIZE`` and ``LOCAL_RANK``, joins a process group (NCCL on CUDA,
gloo on CPU) and trains a DistributedDataParallel copy: gradients are
averaged across processes in backward, so after every step all copies hold
the same parameters (DDP broadcasts rank 0's initial parameters at wrap
time). Each process draws its own share of every global batch and its own
flow-matching noise (generator seeded by rank). Only rank 0 writes files.

``cortex finetune --nproc N`` is a shortcut that re-runs the same command
under ``python -m torch.distributed.run --standalone --nproc-per-node N``.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from collections.abc import Sequence

import torch
import torch.distributed as dist
from torch import nn

from cortex_sdk.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Distributed:
    """Where this process stands: rank, world size, device and backend (``world == 1``: no process group)."""

    rank: int
    world: int
    local_rank: int
    device: torch.device
    backend: str | None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1

    def barrier(self) -> None:
        if self.active:
            dist.barrier()

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """Average scalar values over processes (identity for one process)."""
        if not self.active or not values:
            return values
        keys = sorted(values)
        t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64,
                         device=self.device if self.backend == "nccl" else "cpu")
        dist.all_reduce(t)
        t /= self.world
        return dict(zip(keys, t.tolist()))


def resolve_device(preference: str, local_rank: int = 0) -> torch.device:
    if preference == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    if preference.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"train.device = {preference!r} but CUDA is not available; use 'auto' or 'cpu'")
    if preference == "cuda":
        return torch.device(f"cuda:{local_rank}")
    return torch.device(preference)


def init_distributed(device: str = "auto") -> Distributed:
    """Join the process group when started by torchrun (``WORLD_SIZE > 1``); otherwise a single process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank)
    if world <= 1:
        return Distributed(0, 1, 0, dev, None)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return Distributed(rank, world, local_rank, dev, backend)


def wrap(module: nn.Module, info: Distributed) -> nn.Module:
    """``module`` wrapped in DistributedDataParallel when several processes train (else unchanged)."""
    if not info.active:
        return module
    from torch.nn.parallel import DistributedDataParallel

    ids = [info.device.index] if info.device.type == "cuda" else None
    return DistributedDataParallel(module, device_ids=ids)


def max_parameter_difference(module: nn.Module, info: Distributed) -> float:
    """Largest absolute difference between this process's parameters and any other process's (0 when alone)."""
    if not info.active:
        return 0.0
    flat = torch.cat([p.detach().reshape(-1).float() for p in module.parameters()])
    if info.backend != "nccl":
        flat = flat.cpu()
    gathered = [torch.empty_like(flat) for _ in range(info.world)]
    dist.all_gather(gathered, flat)
    return float(max((g - gathered[0]).abs().max() for g in gathered))


def shutdown(info: Distributed) -> None:
    if info.active and dist.is_initialized():
        dist.destroy_process_group()


def launch(nproc: int, argv: Sequence[str]) -> int:
    """Run ``cortex <argv>`` under torchrun with ``nproc`` processes on this machine; returns the exit code."""
    if not isinstance(nproc, int) or nproc < 1:
        raise ConfigError(f"--nproc {nproc!r} must be an integer >= 1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}",
           "-m", "cortex_cli.main", *argv]
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    return subprocess.call(cmd, env=env)
