"""Run a picture-sized task over many inputs on several cores, with a progress bar.

Two back-ends, both giving results in input order:

- ``"thread"`` (default): a thread pool. OpenCV releases the GIL in ``imread``/``imdecode``,
  ``detectBoard``, ``solvePnP*`` and ``imwrite``, and numpy in its large array operations, so
  two threads use two cores. No start-up cost, no pickling, shared caches; measured faster than
  processes for detection (``benchmarks/detect.py``).
- ``"process"``: a process pool from a ``forkserver`` context (the server starts once from a
  clean state, preloading numpy and cv2, so forking never copies a parent's OpenCV thread pool;
  a script using it needs the usual ``if __name__ == "__main__":`` guard).

Each worker builds its own context once (``setup(*setup_args)``, e.g. an OpenCV detector, which
is not shared between threads) and OpenCV runs single-threaded inside the pool.
"""

from __future__ import annotations

import multiprocessing
import sys
import threading
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from typing import Any, TypeVar

import cv2
from tqdm import tqdm

T = TypeVar("T")
R = TypeVar("R")
C = TypeVar("C")

BACKENDS = ("thread", "process")
_PRELOAD = ["numpy", "cv2", "spherical_calib.pipeline"]
_worker = threading.local()  # the worker's context, per thread (and so per process)
_context: multiprocessing.context.BaseContext | None = None


def progress_enabled(progress: bool) -> bool:
    """A progress bar only when asked and stderr is a terminal."""
    return bool(progress) and sys.stderr.isatty()


def parallel_map(
    func: Callable[[C, T], R],
    items: Sequence[T] | Iterable[T],
    *,
    setup: Callable[..., C],
    setup_args: tuple[Any, ...] = (),
    workers: int = 2,
    backend: str = "thread",
    progress: bool = True,
    desc: str = "",
) -> list[R]:
    """``[func(context, x) for x in items]`` on ``workers`` threads or processes, in order.

    Args:
        func: Called as ``func(context, item)``; module-level (picklable) for processes.
        items: The inputs (picklable for processes).
        setup: Builds a worker's context, once per worker: ``setup(*setup_args)``.
        setup_args: Its arguments (picklable for processes).
        workers: Number of workers; 1 (or fewer) runs here, without a pool.
        backend: ``"thread"`` or ``"process"`` (see the module doc).
        progress: Show a tqdm bar on stderr (only if it is a terminal).
        desc: Label of the bar.

    Returns:
        The results, in the order of ``items``.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    items = list(items)
    workers = min(int(workers), len(items))
    bar = tqdm(
        total=len(items),
        desc=desc,
        file=sys.stderr,
        unit="pic",
        leave=False,
        disable=not progress_enabled(progress),
    )
    threads_before = cv2.getNumThreads()
    try:
        if workers <= 1:
            context = setup(*setup_args)
            out = []
            for item in items:
                out.append(func(context, item))
                bar.update(1)
            return out
        pool: Executor
        if backend == "thread":
            cv2.setNumThreads(1)
            pool = ThreadPoolExecutor(
                workers, initializer=_init_worker, initargs=(setup, setup_args)
            )
        else:
            pool = ProcessPoolExecutor(
                workers,
                mp_context=_process_context(),
                initializer=_init_worker,
                initargs=(setup, setup_args),
            )
        results: list[Any] = [None] * len(items)
        with pool:
            futures = {pool.submit(_run, func, item): i for i, item in enumerate(items)}
            for future in as_completed(futures):
                results[futures[future]] = future.result()
                bar.update(1)
        return results
    finally:
        cv2.setNumThreads(threads_before)
        bar.close()


def _init_worker(setup: Callable[..., Any], setup_args: tuple[Any, ...]) -> None:
    if threading.current_thread() is threading.main_thread():  # a worker process
        cv2.setNumThreads(1)
    _worker.context = setup(*setup_args)


def _run(func: Callable[[Any, Any], Any], item: Any) -> Any:
    return func(_worker.context, item)


def _process_context() -> multiprocessing.context.BaseContext:
    global _context
    if _context is None:
        if "forkserver" in multiprocessing.get_all_start_methods():
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(_PRELOAD)
        else:  # pragma: no cover - not on Linux
            ctx = multiprocessing.get_context("spawn")
        _context = ctx
    return _context
