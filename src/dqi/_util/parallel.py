"""Run a function over blocks of work items on local processes or on Ray, results streamed back.

`map_blocks(fn, items, ...)` splits `items` into blocks of `block_size`, calls `fn(block)` for each
block somewhere, and yields `fn`'s results in completion order (not submission order), so the
caller (the only writer: `dqi label`, `detect`, `predict` and `artifacts` append them to their
journal) saves work as soon as it is done. At most `max_in_flight` blocks are submitted at a time,
so a 100,000-frame dataset never sits in memory as pending tasks. Every local process pool of the
project is `process_pool` (`dqi synth` too, through `map_blocks`).

Backends:
    local, workers=1   in this process (no pickling; the simplest to debug).
    local, workers>1   `process_pool` (forkserver, else spawn); a worker that dies (killed, out of
                       memory) breaks the pool, which raises `WorkerDied`: finished results
                       were already yielded. Scripts that call it need `if __name__ == "__main__":`.
    ray                Ray tasks, one per block, retried by Ray when their worker dies.

`fn` and the items must be picklable for every backend but local with one worker: a module-level
function, or a `functools.partial` of one. A model the blocks need (a detector, a DQI predictor) is
not shipped with them: `fn` carries a small hashable recipe and calls `per_process(recipe)`, which
builds the model once in each worker and reuses it for every later block there.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any, TypeVar

from dqi.errors import ConfigError, DQIError

T = TypeVar("T")
R = TypeVar("R")

BACKENDS = ("local", "ray")


class WorkerDied(DQIError):
    """A local worker process died; results yielded before it are complete and may be kept."""


def default_workers() -> int:
    """The cores this process may use (the CPU affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return max(1, os.cpu_count() or 1)


_BUILT: dict[Any, Any] = {}


def per_process(recipe: Callable[[], R]) -> R:
    """`recipe()`, built the first time this process asks for it and reused afterwards.

    `recipe` must be hashable and compare by value (a frozen dataclass with a `__call__` that loads the
    model), so that the copy a worker unpickles for each block finds the model built for the first one.
    """
    try:
        return _BUILT[recipe]
    except KeyError:
        built = _BUILT[recipe] = recipe()
        return built


def limit_threads() -> None:
    """One thread per worker for OpenCV and torch: the workers, not the libraries, use the cores.

    The initializer of the worker processes; torch is limited through OMP_NUM_THREADS when a worker has
    not imported it yet (importing it here would cost every worker a second it may never need).
    """
    import cv2

    cv2.setNumThreads(1)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    else:
        os.environ["OMP_NUM_THREADS"] = "1"


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """torch's intra-op threads set to `threads` inside the block and restored after it.

    A library call must not leave the process's thread count changed: later work in the process (a
    test, a training run that must match a subprocess bit for bit) would round differently.
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def add_backend_arguments(parser, *, workers_help: str, block_size: bool = True) -> None:
    """`--backend`, `--ray-address`, `--workers` (and `--block-size`), the same for every command that has them.

    A command whose batch already sets how many items a task gets passes `block_size=False`.
    """
    from dqi._util.arguments import add_workers, positive_int

    parser.add_argument("--backend", choices=BACKENDS, default="local",
                        help="local processes or a Ray cluster (pip install 'dqi[ray]')")
    parser.add_argument("--ray-address", metavar="ADDRESS", default=None,
                        help="with --backend ray: a running cluster (auto, HOST:6379, ray://HOST:10001); "
                             "default: start a local Ray")
    add_workers(parser, workers_help)
    if block_size:
        parser.add_argument("--block-size", type=positive_int, metavar="N", default=8, help="items per task")


def model_workers(backend: str, workers: int | None) -> int | None:
    """`workers` for `map_blocks` in a command that runs a model: locally 1 unless asked (this process,
    whose libraries already use every core), with Ray None unless asked (every CPU of the cluster)."""
    return workers if workers is not None or backend == "ray" else 1


def runs_elsewhere(backend: str, workers: int | None) -> bool:
    """Whether `map_blocks` runs the blocks in other processes than this one."""
    return backend == "ray" or (workers or 1) > 1


def ray_device_options(device: str) -> tuple[str, dict[str, Any]]:
    """(device inside a Ray task, task options) for a model on `device`: a CUDA model asks Ray for one GPU.

    Ray gives each such task its own GPU through CUDA_VISIBLE_DEVICES, where it is always `cuda:0`, so a
    `cuda:N` asked for on the command line names a GPU of this machine, not of the task's.
    """
    if device.startswith("cuda"):
        return "cuda", {"num_gpus": 1}
    return device, {}


def check_backend_arguments(args) -> None:
    """ConfigError for a wrong `--workers`/`--block-size`/`--ray-address` combination."""
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {args.workers}")
    if getattr(args, "block_size", 1) < 1:
        raise ConfigError(f"--block-size must be at least 1, got {args.block_size}")
    if args.ray_address is not None and args.backend != "ray":
        raise ConfigError("--ray-address needs --backend ray")


def blocks_of(items: Iterable[T], block_size: int) -> Iterator[list[T]]:
    """Consecutive lists of at most `block_size` items."""
    if block_size < 1:
        raise ConfigError(f"block_size must be >= 1, got {block_size}")
    iterator = iter(items)
    while block := list(itertools.islice(iterator, block_size)):
        yield block


def map_blocks(fn: Callable[[list[T]], R], items: Iterable[T], *, backend: str = "local",
               workers: int | None = None, block_size: int = 8, max_in_flight: int | None = None,
               ray_address: str | None = None, initializer: Callable[[], None] | None = None,
               max_retries: int = 3, ray_options: Mapping[str, Any] | None = None) -> Iterator[R]:
    """Yield `fn(block)` for consecutive blocks of `items`, in completion order.

    Args:
        fn: called with a list of up to `block_size` items; its result must say which items it covers.
        items: the work items (any iterable; consumed lazily).
        backend: "local" (processes on this machine) or "ray".
        workers: local processes, or Ray CPUs asked for in total (a local Ray started here gets that many);
            default: the cores of this machine (Ray: the cluster's).
        block_size: items per call of `fn` (per Ray task).
        max_in_flight: blocks submitted but not yet yielded; default 2 per worker.
        ray_address: a running Ray cluster ("auto", "ray://host:10001", "host:6379"); None starts a local one.
        initializer: run once in each worker process before its first block (local backend with
            workers > 1 and Ray), e.g. to limit the threads of OpenCV.
        max_retries: Ray only: how often a block whose worker died is run again.
        ray_options: Ray only: task options over the default `num_cpus=1`, e.g. `{"num_gpus": 1}` for a
            detector that needs a GPU, or `{"num_cpus": 4}` for a multi-threaded block function.
    """
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if workers is not None and workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    blocks = blocks_of(items, block_size)
    if backend == "ray":
        yield from _map_ray(fn, blocks, workers=workers, max_in_flight=max_in_flight, ray_address=ray_address,
                            initializer=initializer, max_retries=max_retries, options=dict(ray_options or {}))
        return
    workers = default_workers() if workers is None else workers
    if workers == 1:
        for block in blocks:
            yield fn(block)
        return
    yield from _map_local_pool(fn, blocks, workers=workers, max_in_flight=max_in_flight or 2 * workers,
                               initializer=initializer)


def _exit_with(parent: int) -> None:
    """Make this worker process exit when process `parent` (the command) does, however it dies.

    A worker's parent is the forkserver, not the command, so PR_SET_PDEATHSIG cannot see a SIGKILLed
    command: a daemon thread waits on a pidfd of the command instead (readable once it has exited) and
    ends the worker, which lets the forkserver and the resource tracker end too.
    """
    import os
    import threading

    def die() -> None:
        os._exit(1)  # no cleanup: the command that would use the result is gone

    try:
        descriptor = os.pidfd_open(parent)
    except ProcessLookupError:
        die()
    except (AttributeError, OSError):  # no pidfd (not Linux, or an old kernel): poll instead
        def poll() -> None:
            while True:
                time.sleep(0.5)
                try:
                    os.kill(parent, 0)
                except ProcessLookupError:
                    die()
        threading.Thread(target=poll, name="dqi-parent-watch", daemon=True).start()
        return

    def wait() -> None:
        import select

        select.select([descriptor], [], [])
        die()

    threading.Thread(target=wait, name="dqi-parent-watch", daemon=True).start()


def _worker_start(parent: int, initializer: Callable[[], None] | None) -> None:
    _exit_with(parent)
    if initializer is not None:
        initializer()


def process_pool(workers: int, *, initializer: Callable[[], None] | None = None,
                 preload: Iterable[Callable] = ()):
    """The one way this project starts local worker processes: a `ProcessPoolExecutor` of `workers`.

    Not fork: a child forked after OpenCV's thread pool ran in the parent deadlocks in its first
    parallel OpenCV call. forkserver (Linux) forks workers from a clean server process, spawn elsewhere;
    both need the functions and items to be importable/picklable by reference. With forkserver the
    server (started once per process, then reused by later pools) imports the modules of `preload`
    (the block function, the initializer), so each worker forks with them loaded instead of importing
    them again. Every worker exits when this process does, also when it is killed (`_exit_with`).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    context = multiprocessing.get_context(method)
    if method == "forkserver":
        modules = {getattr(getattr(f, "func", f), "__module__", None) for f in (*preload, initializer)}
        context.set_forkserver_preload(sorted(m for m in modules if m and m != "__main__"))
    return ProcessPoolExecutor(max_workers=workers, mp_context=context,
                               initializer=functools.partial(_worker_start, os.getpid(), initializer))


def _map_local_pool(fn, blocks, *, workers, max_in_flight, initializer):
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    pool = process_pool(workers, initializer=initializer, preload=[fn])
    pending = set()
    try:
        for block in blocks:
            pending.add(pool.submit(fn, block))
            if len(pending) >= max_in_flight:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                yield from (future.result() for future in done)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            yield from (future.result() for future in done)
    except BrokenProcessPool as error:
        raise WorkerDied(f"a worker process died ({error}); finished work is kept, run again to resume") from error
    finally:
        # also on KeyboardInterrupt or when the caller stops early: drop what has not started
        pool.shutdown(wait=True, cancel_futures=True)


class RayMissing(ConfigError, ImportError):
    """`--backend ray` without Ray installed."""


def _import_ray():
    try:
        import ray
    except ImportError as error:
        raise RayMissing("the Ray backend needs Ray, an optional extra: pip install 'dqi[ray]'") from error
    return ray


# Ray tasks, one per block, rather than Ray Data: the driver must stay the only writer of the label
# journal (so a retried block is written once, and resume reads one format for both backends), and
# results must stream back as blocks finish. Ray Data would give us a second writer (its own Parquet
# output per block) or a `iter_batches` loop over a pipeline whose planning and operator overhead buys
# nothing for a flat map over a list of frames. With tasks, a worker that dies is retried by Ray
# (`max_retries`, system failures only; an exception raised by `fn` is a result, not a retry).
_INITIALIZED: set[str] = set()


def _run_block(fn, initializer, block):
    # Ray reuses worker processes across tasks: run the initializer once per process.
    if initializer is not None:
        key = f"{getattr(initializer, '__module__', '')}.{getattr(initializer, '__qualname__', repr(initializer))}"
        if key not in _INITIALIZED:
            initializer()
            _INITIALIZED.add(key)
    return fn(block)


def _map_ray(fn, blocks, *, workers, max_in_flight, ray_address, initializer, max_retries, options):
    ray = _import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage reporting unless the user asks
        if ray_address is None:
            ray.init(num_cpus=workers or default_workers(), include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=ray_address, log_to_driver=False)
    pending: list = []
    try:
        resources = ray.cluster_resources()
        cpus = workers or max(1, int(resources.get("CPU", 1)))
        for name, key in (("num_gpus", "GPU"), ("num_cpus", "CPU")):
            # a task asking for more than the cluster has would wait forever ("infeasible" in Ray's log)
            if options.get(name, 0) > resources.get(key, 0):
                raise ConfigError(f"each task asks Ray for {name}={options[name]} but the cluster has "
                                  f"{resources.get(key, 0):g} {key}; use a cluster with them or another --device")
        in_flight = max_in_flight or 2 * cpus
        options = {"num_cpus": 1, **options, "max_retries": max_retries, "retry_exceptions": False}
        task = ray.remote(_run_block).options(**options)
        fn_ref = ray.put(fn)  # shipped once, not once per block
        crashed = (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError)
        for block in itertools.chain(blocks, [None]):
            if block is not None:
                pending.append(task.remote(fn_ref, initializer, block))
            while pending and (block is None or len(pending) >= in_flight):
                done, pending = ray.wait(pending, num_returns=1)
                try:
                    result = ray.get(done[0])
                except crashed as error:
                    raise WorkerDied(f"a block failed {max_retries + 1} times because its Ray worker died "
                                     f"({type(error).__name__}); finished work is kept, run again to resume") from error
                yield result
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started_here:
            ray.shutdown()
