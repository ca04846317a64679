"""The worker processes a command spawns (the sweep's jobs, `harness eval --workers N`'s and
`harness demos record --workers N`'s shards).

One libtorch/OpenMP thread pool per worker process, not one per core per worker: pools
oversubscribed on the same cores spin against each other. On 2 cores, `harness eval
--workers 2` with two threads per worker sampled chained_diffuser's segments at 5-17 s per
macro step against 0.33 s for one worker alone (the same checkpoint, put_cup_in_cabinet)."""

from __future__ import annotations

import contextlib
import os
import signal
import threading

USER_THREADS = int(os.environ["OMP_NUM_THREADS"]) if os.environ.get("OMP_NUM_THREADS", "").isdigit() else None


POLICY_THREADS = 1  # libtorch threads a learned policy runs on in evaluation (harness.episodes.run_keys)


def threads_per_worker(workers: int) -> int:
    """The cores' share of one of `workers` processes (at least one thread)."""
    return max(1, (os.cpu_count() or 1) // max(1, workers))


@contextlib.contextmanager
def one_pool_per_worker(workers: int):
    """Processes spawned inside get threads_per_worker(workers) threads through
    OMP_NUM_THREADS (read when libtorch starts), unless the user set it."""
    if "OMP_NUM_THREADS" in os.environ:
        yield
        return
    os.environ["OMP_NUM_THREADS"] = str(threads_per_worker(workers))
    try:
        yield
    finally:
        os.environ.pop("OMP_NUM_THREADS", None)


@contextlib.contextmanager
def policy_threads():
    """Inside, libtorch runs on POLICY_THREADS threads, whatever the process was given; the
    count it had comes back after. A closed-loop rollout's floats depend on the thread count:
    the same checkpoint on the same episode at 2 threads and at 1 drifted apart from the 4th
    macro step and ended millimetres apart (put_cup_in_cabinet, act3d_regression), while two
    runs at one thread were bit-identical. With one count an episode rolls out the same (its
    outcome, steps and keyposes; not its timings) in a sweep (which gives a training job that
    starts alone every core), in `harness eval` and in a rerun with --trace. Episodes run in
    parallel across workers instead."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(POLICY_THREADS)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextlib.contextmanager
def end_with_this_process():
    """`kill PID` (SIGTERM) of the command ends the workers it spawned inside, as Ctrl-C does
    (the pool's exit terminates them): by default they would run on, orphaned, and a resumed
    sweep would train the same checkpoint folder beside them. What finished is kept."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise SystemExit(f"stopped by signal {signum}: the running workers were ended, what finished is kept; "
                         "the same command resumes")

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def worker_pool(workers: int):
    """A pool of `workers` spawned processes, one share of the cores each, that ends with this
    process (`harness eval --workers N`, `harness demos record --workers N`)."""
    import multiprocessing as mp

    with end_with_this_process(), one_pool_per_worker(workers), mp.get_context("spawn").Pool(workers) as pool:
        yield pool
        # done: let the workers exit by themselves (the pool's exit would terminate them,
        # leaving the semaphores they made, tqdm's lock among them, to the resource tracker's
        # "leaked semaphore" warning); an error or signal still terminates them on the way out
        pool.close()
        pool.join()
