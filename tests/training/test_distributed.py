"""dqi train under torchrun: 2 CPU processes (gloo) against one process with the same global batch.

One torchrun launch runs three trainings in a process group the script starts (the trainers keep it;
a trainer whose setup fails first closes the group it joined itself): a 2-epoch run, then the same
run stopped after epoch 1 and resumed. Each rank saves its final weights, so the test
can check that the ranks agree with each other, that resume gives the uninterrupted result, and
that the 2-rank run equals a single-process run up to float summation order (tolerance 1e-4).

A second launch trains a tiny DBCNN, each run in a process group of its own (the trainer joins and
leaves it), whose S-CNN stream has BatchNorm: on gloo each rank keeps its
own BatchNorm and the trainer averages the running statistics over the ranks after every epoch
(`dqi.training.distributed`). The CUDA path (SyncBatchNorm under NCCL) needs GPUs and is not tested here.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import torch

from dqi.training.train import Trainer, train
from tests.helpers import TINY_SPANET, bn_config, tiny_config, write_toy_labels

SCRIPT = """
import sys
from pathlib import Path

import torch
import torch.distributed as dist

sys.path.insert(0, {tests!r})  # the repository root: `tests` is a package
from tests.helpers import TINY_SPANET, tiny_config
from dqi.errors import DataError
from dqi.training.train import Trainer

labels, out = Path({labels!r}), Path({out!r})
# A trainer whose setup fails after it joined the process group leaves the group. (A spy on the real
# init_process_group shows the trainer did join one.)
joined, init_process_group = [], dist.init_process_group
dist.init_process_group = lambda *args, **kwargs: joined.append(args) or init_process_group(*args, **kwargs)
try:
    with Trainer(tiny_config(out / "missing.parquet", out / "failed")):
        raise AssertionError("the missing label file was not reported")
except DataError:
    pass
dist.init_process_group = init_process_group
assert joined == [("gloo",)] and not dist.is_initialized(), (joined, dist.is_initialized())
# A group the caller started is the caller's: the three runs share it, and it outlives them.
# The linear patch embedding: small's conv stem has BatchNorm, per rank on gloo (the DBCNN runs test that).
dist.init_process_group("gloo")
bn_free = dict(overrides=dict(TINY_SPANET, patch_embedding="linear"))
runs = {{"straight": Trainer(tiny_config(labels, out / "straight", **bn_free))}}
runs["straight"].run()
Trainer(tiny_config(labels, out / "resumed", **bn_free)).run(stop_after_epochs=1)
runs["resumed"] = Trainer(tiny_config(labels, out / "resumed", resume=True, **bn_free))
runs["resumed"].run()
assert dist.is_initialized()
rank = dist.get_rank()
for name, trainer in runs.items():
    torch.save(trainer.model.state_dict(), out / f"{{name}}_rank{{rank}}.pt")
print(f"rank {{rank}} of {{dist.get_world_size()}} per-rank batch {{runs['straight'].batch_per_rank}} done")
dist.destroy_process_group()
"""


# Epoch 1, then a resume to epoch 3; each rank saves its model after both. Each run is its own session:
# it joins a process group and leaves it, so the resume joins a second one.
BN_SCRIPT = """
import os
import sys
from pathlib import Path

import torch
import torch.distributed as dist

sys.path.insert(0, {tests!r})  # the repository root: `tests` is a package
from tests.helpers import bn_config
from dqi.training.train import Trainer

labels, out = Path({labels!r}), Path({out!r})
rank = int(os.environ["RANK"])
first = Trainer(bn_config(labels, out / "bn"))
first.run(stop_after_epochs=1)
assert not dist.is_initialized()
torch.save(first.model.state_dict(), out / f"bn_epoch1_rank{{rank}}.pt")
resumed = Trainer(bn_config(labels, out / "bn", resume=True))
resumed.run()
assert not dist.is_initialized()
torch.save(resumed.model.state_dict(), out / f"bn_rank{{rank}}.pt")
print(f"rank {{rank}} of {{os.environ['WORLD_SIZE']}} done")
"""


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _torchrun(script: str, root: Path, labels: Path) -> tuple[Path, str]:
    """Run `script` (a SCRIPT template) on 2 gloo ranks; returns the folder it writes to and its stdout."""
    out = root / "out"
    out.mkdir()
    path = root / "ddp_script.py"
    path.write_text(script.format(tests=str(Path(__file__).parents[2]), labels=str(labels), out=str(out)))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo"}
    command = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2",
               "--master_addr", "127.0.0.1", "--master_port", str(_free_port()), str(path)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=240, env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return out, result.stdout


@pytest.fixture(scope="module")
def ddp_labels(tmp_path_factory) -> Path:
    return write_toy_labels(tmp_path_factory.mktemp("images"), n=16, seed=2)  # 6 train frames: batches of 4, 2


@pytest.fixture(scope="module")
def distributed_runs(tmp_path_factory, ddp_labels):
    root = tmp_path_factory.mktemp("ddp")
    out, stdout = _torchrun(SCRIPT, root, ddp_labels)
    assert "rank 0 of 2 per-rank batch 2 done" in stdout
    single = train(tiny_config(ddp_labels, root / "single", overrides=dict(TINY_SPANET, patch_embedding="linear")))
    return out, single


@pytest.fixture(scope="module")
def batchnorm_runs(tmp_path_factory, ddp_labels):
    root = tmp_path_factory.mktemp("ddp_bn")
    out, stdout = _torchrun(BN_SCRIPT, root, ddp_labels)
    assert "rank 1 of 2 done" in stdout
    single = Trainer(bn_config(ddp_labels, root / "single"))
    single.run(stop_after_epochs=1)
    return out, single.model.state_dict()


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)


def test_ranks_hold_identical_weights(distributed_runs):
    out, _ = distributed_runs
    for name in ("straight", "resumed"):
        a, b = _weights(out / f"{name}_rank0.pt"), _weights(out / f"{name}_rank1.pt")
        for key in a:
            assert torch.equal(a[key], b[key]), (name, key)


def test_checkpoints_by_rank_zero_equal_its_weights(distributed_runs):
    out, _ = distributed_runs
    checkpoint = _weights(out / "straight" / "last.pt")
    assert checkpoint["epoch"] == 2
    rank0 = _weights(out / "straight_rank0.pt")
    for key, value in rank0.items():
        assert torch.equal(checkpoint["state_dict"][key], value), key
    assert not list((out / "straight").glob("*.tmp"))  # rank 1 wrote nothing half-finished
    assert json.loads((out / "straight" / "summary.json").read_text())["world_size"] == 2


def test_resume_under_ddp_equals_uninterrupted(distributed_runs):
    out, _ = distributed_runs
    a, b = _weights(out / "straight_rank0.pt"), _weights(out / "resumed_rank0.pt")
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_two_ranks_match_one_process_with_the_same_global_batch(distributed_runs):
    out, single = distributed_runs
    ddp = _weights(out / "straight_rank0.pt")
    one = _weights(single / "last.pt")["state_dict"]
    worst = max(float((ddp[key].float() - one[key].float()).abs().max()) for key in one)
    assert worst < 1e-4, f"largest weight difference {worst}"
    ddp_metrics = pd.read_csv(out / "straight" / "metrics.csv")
    one_metrics = pd.read_csv(single / "metrics.csv")
    # Validation predictions gathered from both ranks (padding dropped) give the single-process metrics.
    for column in ("train_loss", "val_srcc", "val_plcc", "val_rmse"):
        pd.testing.assert_series_equal(ddp_metrics[column], one_metrics[column], atol=1e-4, rtol=1e-4)


def _batchnorm_stats(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {key: value for key, value in state.items()
            if key.endswith(("running_mean", "running_var", "num_batches_tracked"))}


def test_batchnorm_running_stats_identical_across_ranks(batchnorm_runs):
    out, _ = batchnorm_runs
    for name, steps in (("bn_epoch1", 1), ("bn", 3)):
        rank0, rank1 = _weights(out / f"{name}_rank0.pt"), _weights(out / f"{name}_rank1.pt")
        stats = _batchnorm_stats(rank0)
        assert len(stats) == 6  # scnn.1 and scnn.4: running mean, variance, batch count
        for key, value in stats.items():
            assert torch.equal(value, rank1[key]), (name, key)
        for layer in ("scnn.1", "scnn.4"):  # they moved from their start (mean 0, variance 1)
            assert stats[f"{layer}.num_batches_tracked"] == steps
            assert float(stats[f"{layer}.running_mean"].abs().max()) > 1e-3
            assert float((stats[f"{layer}.running_var"] - 1).abs().max()) > 1e-3
        for key in rank0:  # the weights agree too, as for SPA-NET
            assert torch.equal(rank0[key], rank1[key]), (name, key)
    checkpoint = _weights(out / "bn" / "last.pt")  # what rank 0 wrote is what both ranks hold
    assert checkpoint["epoch"] == 3
    for key, value in _batchnorm_stats(_weights(out / "bn_rank0.pt")).items():
        assert torch.equal(checkpoint["state_dict"][key], value), key


def test_batchnorm_running_mean_is_the_global_batch_mean(batchnorm_runs):
    # After the first step both ranks' first BatchNorm layer saw the input of one process with the same
    # global batch (same weights, half the frames each): the average of the two running means is that
    # process's running mean, which neither rank's own would be. Later layers differ: each rank normalised
    # with its own half's statistics.
    out, single = batchnorm_runs
    ddp = _weights(out / "bn_epoch1_rank0.pt")
    torch.testing.assert_close(ddp["scnn.1.running_mean"], single["scnn.1.running_mean"], rtol=1e-5, atol=1e-6)
    assert float(single["scnn.1.running_mean"].abs().max()) > 1e-3
