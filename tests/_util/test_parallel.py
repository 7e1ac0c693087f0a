"""dqi.parallel: local and Ray backends give the same results; a dying worker loses and repeats nothing."""

from __future__ import annotations

import os
import subprocess
import sys
from functools import partial

import pandas as pd
import pytest

from dqi._util.parallel import WorkerDied, blocks_of, map_blocks
from dqi.cli import main
from dqi.datasets import open_dataset, read_detections
from dqi.errors import ConfigError
from dqi.quality.labeling import _Job, _journal, _label_block, _table, label_dataset
from tests.helpers import write_dataset
from tests.worker_faults import kill_once_mid_block


def square_block(block: list[int]) -> list[tuple[int, int, int]]:
    return [(x, x * x, os.getpid()) for x in block]


def die_on(bad: int, block: list[int]) -> list[int]:
    if bad in block:
        os._exit(3)  # the worker process vanishes, as when the OOM killer takes it
    return block


def test_blocks_and_argument_checks():
    assert list(blocks_of(range(7), 3)) == [[0, 1, 2], [3, 4, 5], [6]]
    assert list(blocks_of([], 3)) == []
    with pytest.raises(ConfigError, match="block_size"):
        list(blocks_of(range(3), 0))
    with pytest.raises(ConfigError, match="'spark'"):
        list(map_blocks(square_block, range(3), backend="spark"))
    with pytest.raises(ConfigError, match="workers"):
        list(map_blocks(square_block, range(3), workers=0))


@pytest.mark.parametrize("workers", [1, 2])
def test_local_backend_yields_every_block_once(workers):
    results = list(map_blocks(square_block, range(23), workers=workers, block_size=4, max_in_flight=3))
    assert len(results) == 6
    assert sorted(x for block in results for x, _, _ in block) == list(range(23))
    assert all(square == x * x for block in results for x, square, _ in block)
    pids = {pid for block in results for _, _, pid in block}
    assert (pids == {os.getpid()}) if workers == 1 else (os.getpid() not in pids)


def test_local_worker_death_raises_after_the_finished_blocks():
    seen = []
    with pytest.raises(WorkerDied, match="run again to resume"):
        for result in map_blocks(partial(die_on, 9), range(12), workers=2, block_size=2, max_in_flight=2):
            seen.extend(result)
    assert 9 not in seen and set(seen) <= set(range(12))


def test_ray_backend_without_ray_says_how_to_install(tmp_path):
    root, results, _ = write_dataset(tmp_path / "kitti", n=2)
    code = ("import sys; sys.modules['ray'] = None\n"  # what `import ray` does where Ray is not installed
            "from dqi.cli import main\n"
            f"sys.exit(main(['label', '--dataset', 'kitti:{root}', '--detections', '{results}', "
            f"'--out', '{tmp_path / 'l.parquet'}', '--backend', 'ray', '--no-progress']))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    assert "pip install 'dqi[ray]'" in run.stderr


# ---------------------------------------------------------------- Ray (skipped where it is not installed)
# `ray_cluster` (tests/conftest.py): a local Ray of 2 CPUs

def test_ray_gives_the_same_rows_as_local_and_resumes_the_same_journal(ray_cluster, tmp_path):
    root, results, _ = write_dataset(tmp_path / "kitti", n=8)
    local = label_dataset(f"kitti:{root}", results, tmp_path / "local.parquet", workers=2, progress=False)
    out = tmp_path / "ray.parquet"
    partial_run = label_dataset(f"kitti:{root}", results, out, workers=1, progress=False, stop_after=3)  # local ...
    assert not partial_run.complete
    status = main(["label", "--dataset", f"kitti:{root}", "--detections", str(results), "--out", str(out),
                   "--backend", "ray", "--workers", "2", "--block-size", "2", "--no-progress"])  # ... then Ray
    assert status == 0
    want, got = pd.read_parquet(local.out), pd.read_parquet(out)
    pd.testing.assert_frame_equal(got, want, check_exact=True)
    again = label_dataset(f"kitti:{root}", results, out, backend="ray", workers=2, progress=False)
    assert (again.n_resumed, again.n_computed) == (8, 0)


def test_ray_retries_a_block_whose_worker_is_killed_and_writes_it_once(ray_cluster, tmp_path):
    root, results, _ = write_dataset(tmp_path / "kitti", n=8)
    dataset = open_dataset(f"kitti:{root}")
    detections = read_detections(results, dataset)
    job = _Job(mode="tp", iou=0.5, class_agnostic=False, dataset="kitti", attribute_names=dataset.attribute_names,
               settings_hash="test")
    items = [(frame, dataset.ground_truth(frame), detections[frame.frame_id]) for frame in dataset.frames]
    marker = tmp_path / "killed.pid"
    fn = partial(kill_once_mid_block, str(marker), partial(_label_block, job))
    journal = _journal(tmp_path / "labels.parquet")
    journal.start({"settings_hash": "test"})
    for rows in map_blocks(fn, items, backend="ray", workers=2, block_size=4):
        journal.append(_table(rows, dataset.attribute_names))  # as label_dataset does: one writer, in the driver
    assert marker.exists()  # a worker was killed in the middle of a block
    written = pd.DataFrame(journal.read())
    assert sorted(written["frame_id"]) == [frame.frame_id for frame in dataset.frames]  # none lost, none twice
    direct = pd.DataFrame(_label_block(job, items))
    pd.testing.assert_frame_equal(written.sort_values("frame_id").reset_index(drop=True), direct,
                                  check_dtype=False, check_exact=True)


def assigned_resources(block: list[int]) -> list[dict]:
    import ray

    return [ray.get_runtime_context().get_assigned_resources() for _ in block]


def test_ray_options_reserve_resources_per_task(ray_cluster):
    default = list(map_blocks(assigned_resources, range(2), backend="ray", block_size=1))
    assert default == [[{"CPU": 1.0}]] * 2
    two = list(map_blocks(assigned_resources, range(2), backend="ray", block_size=1, ray_options={"num_cpus": 2}))
    assert two == [[{"CPU": 2.0}]] * 2


def test_a_task_asking_for_more_than_the_cluster_has_fails_at_once(ray_cluster):
    # the local Ray has no GPU: a CUDA detector's tasks would otherwise wait forever
    with pytest.raises(ConfigError, match="num_gpus=1 but the cluster has 0 GPU"):
        list(map_blocks(square_block, range(2), backend="ray", ray_options={"num_gpus": 1}))
