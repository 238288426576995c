"""Worker processes for work that splits into independent jobs (benchmark episodes, benchmarks).

Spawned, not forked: Panda3D, PyAV and torch's thread pools do not survive a fork. Each worker
gets its share of the cores for torch (batch-1 inference and the simulator use one core far
better than two halves of two). On Linux workers do not outlive the command: each asks the
kernel to end it when its parent dies (even of SIGKILL), and a SIGTERM to the parent stops them
first.
"""

import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager

from lerobot_cil.runtime.machine import available_cores

_PR_SET_PDEATHSIG = 1  # prctl(2)


def threads_per_worker(workers: int) -> int:
    return max(1, available_cores() // max(1, workers))


def set_torch_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def die_with_parent() -> None:
    """In a spawned worker process: the kernel sends it SIGTERM when its parent dies (Linux only).
    A parent that died while the worker was still starting up is caught here: the worker ends."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    parent = multiprocessing.parent_process()
    if parent is not None and os.getppid() != parent.pid:  # already gone, before the request
        os._exit(128 + signal.SIGTERM)


def unwind_on_sigterm() -> None:
    """SIGTERM raises SystemExit(143) in this process's main thread, so that `with` blocks and
    `finally` clauses run (LeRobot's own encoder pool joins its processes) before it ends."""
    signal.signal(signal.SIGTERM, _exit_on_sigterm)


def _start(initializer: Callable, initargs: tuple) -> None:
    die_with_parent()
    initializer(*initargs)


def _exit_on_sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)  # unwinds the with-block, which stops the workers


@contextmanager
def sigterm_unwinds() -> Iterator[None]:
    """Within the block (on the main thread), SIGTERM raises SystemExit(143) instead of ending
    the process at once, so that the block's cleanup (stopping its workers) runs."""
    main = threading.current_thread() is threading.main_thread()  # only there may signals be handled
    if not main or signal.getsignal(signal.SIGTERM) is signal.SIG_IGN:  # ignored on purpose: stays so
        yield
        return
    previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


@contextmanager
def worker_pool(workers: int, initializer: Callable, initargs: tuple = ()) -> Iterator[ProcessPoolExecutor]:
    """`workers` spawned processes, each set up by `initializer(*initargs)`. When the with-block
    raises (a failed job, Ctrl-C, SIGTERM) the queued jobs are dropped and the running workers
    stopped at once, so nothing half-done goes on; otherwise the pool waits for them."""
    pool = ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_start,
        initargs=(initializer, initargs),
    )
    try:
        with sigterm_unwinds():
            yield pool
    except BaseException:
        for process in list((getattr(pool, "_processes", None) or {}).values()):
            process.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
