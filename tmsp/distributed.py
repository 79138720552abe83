"""Data-parallel training under torchrun: which process this is, its process group, gradient sums.

``torchrun --nproc_per_node N`` sets ``WORLD_SIZE``, ``RANK`` and ``LOCAL_RANK`` (and the rendezvous
address); ``context_from_env`` reads them, ``process_group`` starts the group (gloo on CPU, nccl with
one CUDA device per local rank) and always destroys it. Without those variables, or with one process,
every helper here is a no-op and training runs exactly as it does without torchrun.

Gradients are summed with one explicit ``all_reduce`` per step (``sum_gradients``) rather than
through ``DistributedDataParallel``: the last global batch of an epoch can leave a rank a smaller
part than the others, or none at all, and DDP's average is the mean loss only when every part has
the same size (and it needs every rank to run a forward pass).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistContext:
    """This process's place in a data-parallel run; the defaults are a plain single-process run."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        """Whether this process is rank 0, the one that writes files and reports."""
        return self.rank == 0

    @property
    def backend(self) -> str:
        """The collective backend for this process's device: nccl for CUDA, gloo for CPU."""
        return "nccl" if self.device.type == "cuda" else "gloo"


def context_from_env(env: Mapping[str, str] | None = None) -> DistContext:
    """The context torchrun's variables describe (``os.environ`` by default); one process without them.

    With ``WORLD_SIZE`` > 1, ``RANK`` and ``LOCAL_RANK`` are required; the device is
    ``cuda:LOCAL_RANK`` when CUDA is available, the CPU otherwise."""
    env = os.environ if env is None else env
    world_size = int(env.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistContext()
    try:
        rank, local_rank = int(env["RANK"]), int(env["LOCAL_RANK"])
    except KeyError as error:
        raise ValueError(f"WORLD_SIZE={world_size} but {error.args[0]} is not set: launch with torchrun") \
            from error
    if not 0 <= rank < world_size:
        raise ValueError(f"RANK must be in [0, WORLD_SIZE={world_size}), got {rank}")
    device = torch.device("cuda", local_rank) if torch.cuda.is_available() else torch.device("cpu")
    return DistContext(rank=rank, world_size=world_size, local_rank=local_rank, device=device)


@contextmanager
def process_group(ctx: DistContext) -> Iterator[None]:
    """The default process group of ``ctx`` (rendezvous from torchrun's MASTER_ADDR/MASTER_PORT),
    destroyed on leaving, on error too. Nothing to start for one process, or when the caller has
    started a group already (it is the caller's to destroy, and must be of ``ctx``'s size)."""
    if ctx.world_size == 1:
        yield
        return
    if dist.is_initialized():
        if dist.get_world_size() != ctx.world_size:
            raise ValueError(f"a process group of {dist.get_world_size()} processes is running, "
                             f"WORLD_SIZE says {ctx.world_size}")
        yield
        return
    if ctx.device.type == "cuda":
        torch.cuda.set_device(ctx.device)
    dist.init_process_group(ctx.backend, rank=ctx.rank, world_size=ctx.world_size)
    try:
        yield
    finally:
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    """Wait until every rank gets here."""
    if ctx.world_size == 1:
        return
    if ctx.device.type == "cuda":
        dist.barrier(device_ids=[ctx.local_rank])
    else:
        dist.barrier()


@contextmanager
def main_process_first(ctx: DistContext) -> Iterator[None]:
    """Rank 0 runs the block first, the others once it is done: what rank 0 writes there (a cache),
    the others then read, and no two processes write the same file."""
    if not ctx.is_main:
        barrier(ctx)
    yield
    if ctx.is_main:
        barrier(ctx)


def rank_part(ctx: DistContext, idx: torch.Tensor) -> torch.Tensor:
    """This rank's contiguous part of a global batch of indices: ``len(idx) / world_size`` of them for a
    full batch, balanced parts (possibly empty) for a smaller last one."""
    return idx if ctx.world_size == 1 else idx.tensor_split(ctx.world_size)[ctx.rank]


def sum_gradients(ctx: DistContext, params: list[torch.nn.Parameter], loss: torch.Tensor) -> float:
    """Sum every rank's gradients of ``params``, and ``loss``, in one all_reduce; returns the summed loss.

    Each rank back-propagates its part's mean loss weighted by the part's share of the global batch,
    so the sums are the global batch's mean loss and its gradient, as one process computes them. A
    parameter without a gradient on every rank keeps none (AdamW then skips it, as in one process)."""
    if ctx.world_size == 1:
        return float(loss.detach())
    grads = [torch.zeros_like(p) if p.grad is None else p.grad for p in params]
    has_grad = torch.tensor([p.grad is not None for p in params], dtype=loss.dtype, device=loss.device)
    flat = torch.cat([g.reshape(-1) for g in grads] + [has_grad, loss.detach().reshape(1)])
    dist.all_reduce(flat)
    summed = flat[: -len(params) - 1].split([g.numel() for g in grads])
    for p, g, used in zip(params, summed, flat[-len(params) - 1 : -1].tolist()):
        p.grad = g.view_as(p).clone() if used else None
    return float(flat[-1])


def broadcast_float(ctx: DistContext, value: float) -> float:
    """Rank 0's ``value`` on every rank."""
    if ctx.world_size == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=ctx.device)
    dist.broadcast(t, 0)
    return float(t)


def broadcast_module(ctx: DistContext, module: torch.nn.Module) -> None:
    """Copy rank 0's parameters and buffers into every rank's ``module`` (as DDP does at its start)."""
    if ctx.world_size > 1:
        for tensor in module.state_dict().values():
            dist.broadcast(tensor, 0)


def seed_rank(ctx: DistContext, seed: int, epoch: int) -> None:
    """Seed torch's global RNG (dropout's) from (seed, epoch, rank) when there are several ranks.

    Ranks then draw different dropout masks, and a resumed run draws the same ones as an
    uninterrupted run (out/last holds rank 0's RNG state only). One process keeps its RNG stream."""
    if ctx.world_size > 1:
        torch.manual_seed(int(np.random.SeedSequence([seed, epoch, ctx.rank]).generate_state(1)[0]))
