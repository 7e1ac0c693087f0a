"""torchrun / DistributedDataParallel plumbing of `dqi train`: ranks, the process group, the DDP wrap.

Under `torchrun` every process reads `RANK`, `WORLD_SIZE` and `LOCAL_RANK`; without it the world
size is 1 and every helper here is a no-op, so the trainer has one code path. The process group is
NCCL on CUDA devices and gloo on the CPU.

BatchNorm (the CNN baselines `dbcnn`, `hyperiqa` and `tres` have it; SPA-NET and the ViT use
LayerNorm only) needs care under DDP, which all-reduces gradients but not the running statistics:

- NCCL (CUDA): BatchNorm layers become `torch.nn.SyncBatchNorm`, so the batch statistics of every
  training forward are computed over the global batch, as in one process with the same batch, and
  every rank updates its running statistics with the same numbers. Not run on the development
  machine (it has no GPU); only the gloo path below is tested.
- gloo (CPU): SyncBatchNorm works on GPUs only, so each rank normalises with the statistics of its
  own share of the batch. DDP's default (`forward_sync_buffers`) would copy rank 0's buffers to the
  others at every forward, so the running statistics would see rank 0's frames only, and after the
  last step of an epoch the ranks would hold different ones. Here DDP does not sync buffers during
  training; instead `average_batchnorm_stats` sets every rank's running mean and variance to their
  mean over the ranks at the end of each epoch, before validation and the checkpoint. Running
  statistics never feed back into a training forward and their update is linear, so this equals
  averaging after every step: the running mean is that of the global-batch means (the sampler's
  padding repeats count twice), the running variance that of the ranks' own variances, which
  leaves out the spread between the ranks' means.
"""

from __future__ import annotations

import hashlib
import itertools
import os
from dataclasses import dataclass

import torch
from torch import nn

from dqi._util.arguments import check_device
from dqi.errors import ConfigError

__all__ = ["Distributed", "resolve_device"]

_BATCHNORM = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)  # SyncBatchNorm is none of these
_GROUPS = itertools.count()  # process groups this process has opened (`init_process_group`)


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """torch.device of "auto", "cpu", "cuda" (under torchrun: cuda:LOCAL_RANK) or "cuda:N"."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        check_device(name)
        if name == "cuda":
            name = f"cuda:{local_rank}"
    elif name != "cpu":
        raise ConfigError(f"device must be auto, cpu, cuda or cuda:N, got {name!r}")
    return torch.device(name)


def _plain_batchnorm(model: nn.Module) -> list[nn.Module]:
    """BatchNorm layers of `model` that keep running statistics and are not SyncBatchNorm."""
    return [module for module in model.modules() if isinstance(module, _BATCHNORM) and module.track_running_stats]


@dataclass(frozen=True)
class Distributed:
    """Where this process stands under torchrun (world size 1 without it)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_environment(cls) -> Distributed:
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        return cls(int(os.environ.get("RANK", "0")), world_size, int(os.environ.get("LOCAL_RANK", "0")))

    # -- process group -----------------------------------------------------------------------------
    def init_process_group(self, device: torch.device) -> bool:
        """Join the process group (NCCL on CUDA, gloo on the CPU) unless it exists or the world is 1.

        Returns:
            whether this call started it (its caller then owns it and closes it with `close`).
        """
        if not self.enabled or torch.distributed.is_initialized():
            return False
        # torch names every new default group alike (it resets its count when one is destroyed), so a
        # second group in this process would meet under the first one's keys in torchrun's store and
        # could read their stale addresses (seen: 2 hangs in 3 launches). A prefix per group keeps them
        # apart; every rank opens the same sequence of groups, so they agree on it.
        store, _, _ = next(torch.distributed.rendezvous("env://"))
        options = {"store": torch.distributed.PrefixStore(f"dqi/group{next(_GROUPS)}", store),
                   "rank": self.rank, "world_size": self.world_size}
        if device.type == "cuda":
            torch.cuda.set_device(device)
            torch.distributed.init_process_group("nccl", device_id=device, **options)
        else:
            # Two processes sharing the cores each get their share of intra-op threads.
            local_world = int(os.environ.get("LOCAL_WORLD_SIZE", self.world_size))
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // local_world))
            torch.distributed.init_process_group("gloo", **options)
        return True

    def close(self) -> None:
        if self.enabled and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()

    # -- the model ---------------------------------------------------------------------------------
    def wrap(self, model: nn.Module, device: torch.device) -> tuple[nn.Module, nn.Module]:
        """(model, network): the bare model (its BatchNorm converted to SyncBatchNorm under NCCL) and
        the module to train (DistributedDataParallel around it; the model itself when the world is 1).

        `model` must already be on `device`; the returned model shares its parameters.
        """
        if not self.enabled:
            return model, model
        if _plain_batchnorm(model) and torch.distributed.get_backend() == "nccl":
            model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
        # Per-rank BatchNorm (gloo) averages its statistics itself (average_batchnorm_stats); DDP's
        # broadcast of rank 0's buffers at every forward would throw the other ranks' away. Models
        # without it keep DDP's default. Buffers are broadcast from rank 0 once at construction either way.
        device_ids = [device.index] if device.type == "cuda" else None
        network = nn.parallel.DistributedDataParallel(model, device_ids=device_ids,
                                                      forward_sync_buffers=not _plain_batchnorm(model))
        return model, network

    def average_batchnorm_stats(self, model: nn.Module) -> None:
        """Set the running mean and variance of every per-rank BatchNorm layer to their mean over the ranks.

        Called at the end of each training epoch; a no-op without such layers (SPA-NET, SyncBatchNorm).
        `num_batches_tracked` is the same on every rank already (one per training forward).
        """
        layers = _plain_batchnorm(model)
        if not self.enabled or not layers:
            return
        buffers = [buffer for layer in layers for buffer in (layer.running_mean, layer.running_var)]
        flat = torch.cat([buffer.detach().reshape(-1).double() for buffer in buffers])
        torch.distributed.all_reduce(flat)
        flat /= self.world_size
        with torch.no_grad():
            for buffer, mean in zip(buffers, flat.split([buffer.numel() for buffer in buffers])):
                buffer.copy_(mean.view_as(buffer))

    def check_replicas(self, model: nn.Module) -> None:
        """Under DDP every rank must hold the same weights and buffers; a mismatch is a bug, never a result."""
        if not self.enabled:
            return
        digest = hashlib.sha256()
        for tensor in model.state_dict().values():
            digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
        digests = self.gather(digest.hexdigest())
        if len(set(digests)) != 1:
            raise RuntimeError(f"DDP ranks hold different weights after training: {digests}")

    # -- collectives -------------------------------------------------------------------------------
    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()

    def sum(self, *values: float) -> list[float]:
        """Sum of each value over the ranks (float64)."""
        tensor = torch.tensor(values, dtype=torch.float64)
        if self.enabled:
            if torch.distributed.get_backend() == "nccl":
                tensor = tensor.cuda()
            torch.distributed.all_reduce(tensor)
        return tensor.cpu().tolist()

    def gather(self, value) -> list:
        """`value` of every rank, in rank order (any picklable object)."""
        if not self.enabled:
            return [value]
        gathered = [None] * self.world_size
        torch.distributed.all_gather_object(gathered, value)
        return gathered
