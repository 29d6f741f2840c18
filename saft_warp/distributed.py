"""One training run over several processes with PyTorch's own distributed engine (torchrun; NCCL on CUDA,
gloo on the CPU).

    torchrun --nproc_per_node=2 -m saft_warp.train --distributed --num-envs 2048 ...

Each rank simulates, renders and scores its own share of the worlds. PPO's gradients are averaged by rsl-rl's
own multi-GPU code (``PPO.reduce_parameters``), which ``saft_warp.rl.ppo.DistributedRunner`` switches on for a
process group initialised here (rsl-rl's runner would otherwise insist on NCCL and ``cuda:{LOCAL_RANK}``). The LoRA adapters'
gradients are averaged in each SAFT update (:func:`average_gradients`), so the adapters stay identical on
every rank. Nothing here runs unless ``--distributed`` is given: single-process runs are unchanged.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterable

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Rank:
    """Where this process stands in the run."""

    rank: int = 0
    """Global rank (0 logs, checkpoints and writes videos)."""
    world_size: int = 1
    """Number of processes in the run."""
    local_rank: int = 0
    """Rank on this host (picks the GPU)."""

    @property
    def is_main(self) -> bool:
        return self.rank == 0


SINGLE = Rank()


def is_active() -> bool:
    """True when a process group with more than one rank is initialised."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def current() -> Rank:
    """This process's rank (``SINGLE`` without a process group)."""
    if not (dist.is_available() and dist.is_initialized()):
        return SINGLE
    return Rank(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def init(device: str) -> tuple[Rank, str]:
    """Join the run torchrun started (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT in the environment).

    ``device`` is ``auto``, ``cpu`` or ``cuda[:i]``: on CUDA each rank takes ``cuda:{LOCAL_RANK}`` and the NCCL
    backend, on the CPU gloo. Returns (rank, the device this rank uses). An already-initialised group is reused.
    """
    missing = [k for k in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing and not dist.is_initialized():
        raise ValueError(f"--distributed needs torchrun's environment (missing {', '.join(missing)}): launch with "
                         "torchrun --nproc_per_node=K -m saft_warp.train --distributed ...")
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: CUDA is not available")
        if local_rank >= torch.cuda.device_count():
            raise ValueError(f"LOCAL_RANK {local_rank} but only {torch.cuda.device_count()} CUDA devices")
        device = f"cuda:{local_rank}"
        torch.cuda.set_device(local_rank)
        backend = "nccl"
    elif device == "cpu":
        backend = "gloo"
    else:
        raise ValueError(f"--distributed runs on cpu or cuda devices, got --device {device}")
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, rank=int(os.environ["RANK"]),
                                world_size=int(os.environ["WORLD_SIZE"]))
    return current(), device


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def local_share(total: int, rank: Rank) -> int:
    """Worlds simulated by each rank: ``total / world_size`` (ValueError unless it divides)."""
    if total % rank.world_size:
        raise ValueError(f"--num-envs {total} is not divisible by the {rank.world_size} ranks")
    return total // rank.world_size


def average_gradients(params: Iterable[torch.nn.Parameter]) -> None:
    """All-reduce (sum, then divide by the world size) the gradients of ``params``, in one flat buffer.

    A parameter without a gradient on this rank counts as zero, so that every rank reduces the same buffer.
    """
    params = list(params)
    if not params or not is_active():
        return
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= dist.get_world_size()
    offset = 0
    for p, g in zip(params, grads):
        n = g.numel()
        p.grad = flat[offset:offset + n].view_as(p).clone()
        offset += n


@torch.no_grad()
def broadcast_tensors(tensors: Iterable[torch.Tensor], src: int = 0) -> None:
    """Overwrite ``tensors`` in place with rank ``src``'s values."""
    if not is_active():
        return
    for t in tensors:
        dist.broadcast(t.data, src=src)
