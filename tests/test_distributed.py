"""dqi train under torchrun: 2 CPU processes (gloo) against one process with the same global batch.

One torchrun launch runs three trainings (the process group is kept between them): a 2-epoch run,
then the same run stopped after epoch 1 and resumed. Each rank saves its final weights, so the test
can check that the ranks agree with each other, that resume gives the uninterrupted result, and
that the 2-rank run equals a single-process run up to float summation order (tolerance 1e-4).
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

from dqi.train import train
from test_train import tiny_config, write_toy_labels

SCRIPT = """
import sys
from pathlib import Path

import torch
import torch.distributed as dist

sys.path.insert(0, {tests!r})
from test_train import tiny_config
from dqi.train import Trainer

labels, out = Path({labels!r}), Path({out!r})
runs = {{"straight": Trainer(tiny_config(labels, out / "straight"))}}
runs["straight"].run()
Trainer(tiny_config(labels, out / "resumed")).run(stop_after_epochs=1)
runs["resumed"] = Trainer(tiny_config(labels, out / "resumed", resume=True))
runs["resumed"].run()
rank = dist.get_rank()
for name, trainer in runs.items():
    torch.save(trainer.model.state_dict(), out / f"{{name}}_rank{{rank}}.pt")
print(f"rank {{rank}} of {{dist.get_world_size()}} per-rank batch {{runs['straight'].batch_per_rank}} done")
dist.destroy_process_group()
"""


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def distributed_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    labels = write_toy_labels(root / "images", n=16, seed=2)  # 10 train frames: batches of 4, 4, 2
    out = root / "out"
    out.mkdir()
    script = root / "ddp_script.py"
    script.write_text(SCRIPT.format(tests=str(Path(__file__).parent), labels=str(labels), out=str(out)))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo"}
    command = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2",
               "--master_addr", "127.0.0.1", "--master_port", str(_free_port()), str(script)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=240, env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "rank 0 of 2 per-rank batch 2 done" in result.stdout
    single = train(tiny_config(labels, root / "single"))
    return out, single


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
