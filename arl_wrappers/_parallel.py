"""Blocks of CPU work shared among persistent worker threads, one torch thread each.

EPD (``acquisition.EPD``) and the fused REPS divergences
(``policy_search.rank_one.reps_rank_one_kl``) run many small torch operations per block
of rows. With torch's own intra-op threads every one of them forks and joins a team of
OpenMP threads, and on a machine whose other cores are busy each join waits for a
descheduled thread (measured: 10-100x slower with 2 threads on a loaded 2-core
machine). Here the blocks are shared instead among ``torch.get_num_threads()``
threads (the calling thread and persistent workers) that each run their operations on
one thread: a core works on a block from start to end, and a busy core only slows its
own block. Torch operations release the GIL while they compute, so they run in parallel.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
from collections.abc import Callable, Iterator
from typing import Any

import torch

__all__ = [
    "THREADED",
    "caller_on_one_thread",
    "in_worker",
    "n_workers",
    "run_blocks",
    "scratch_tensor",
    "thread_scratch",
]

#: share blocks among worker threads on CPU (False: one block at a time on the calling
#: thread, each operation parallel by itself)
THREADED = True

_LOCAL = threading.local()


class _Pool:
    """Persistent daemon worker threads, each with one OpenMP/MKL thread.

    Made on first use (one per worker asked for, besides the calling thread) and kept,
    with their scratch dicts,
    so that a call pays neither thread start-up nor fresh pages for its buffers. A
    worker sets its own thread count to 1; the process-wide count that this changes
    is restored on the calling thread after every call (:func:`run_blocks`).
    """

    def __init__(self) -> None:
        self._reset()

    def _reset(self) -> None:
        """Forget the workers (a forked child has none of its parent's threads)."""
        self._pid = os.getpid()
        self._lock = threading.Lock()
        self._tasks: list[queue.SimpleQueue] = []

    def run(
        self,
        n: int,
        job: Callable[[dict[str, Any]], None],
        meanwhile: Callable[[], None] | None = None,
    ) -> None:
        """Run ``job(scratch)`` on ``n`` threads at once: ``n − 1`` workers and the
        calling thread, which first runs ``meanwhile()`` (so that no more than ``n``
        threads compute at a time); re-raise the first error (the caller's first).

        ``meanwhile()`` runs with the calling thread marked (:func:`_in_meanwhile`) so
        that a :func:`run_blocks` inside it runs its blocks inline, as on a worker,
        instead of waiting for this lock, which this call holds until its workers are
        done; it is not made a worker otherwise (:func:`in_worker` stays False, its
        torch thread count is left as it is).

        The workers run ``job`` in the calling thread's inference mode (a thread-local
        setting): inside ``torch.inference_mode()`` the caller's outputs are inference
        tensors, which a worker outside it could not write."""
        if self._pid != os.getpid():
            self._reset()
        with self._lock:  # one call at a time: the workers are shared
            while len(self._tasks) < n - 1:
                tasks: queue.SimpleQueue = queue.SimpleQueue()
                threading.Thread(target=_serve, args=(tasks,), daemon=True).start()
                self._tasks.append(tasks)
            done: queue.SimpleQueue = queue.SimpleQueue()
            inference = torch.is_inference_mode_enabled()
            for tasks in self._tasks[: n - 1]:
                tasks.put((job, done, inference))
            errors: list[BaseException | None] = []
            try:
                if meanwhile is not None:
                    _run_meanwhile(meanwhile)
                _as_worker(job)
            except BaseException as exc:  # noqa: BLE001 - re-raised below
                errors.append(exc)
            errors += [done.get() for _ in range(n - 1)]
        for err in errors:
            if err is not None:
                raise err


def thread_scratch() -> dict[str, Any]:
    """The calling thread's own scratch dict, kept between calls: buffers there keep
    their pages (a fresh large tensor costs a page fault per 4 KiB on first touch). A
    worker's blocks get its dict; on any other thread, what it keeps under a key is
    overwritten by its next use of that key. Outside ``torch.inference_mode()`` the
    entries made inside it are dropped first (see :func:`_forget_inference`)."""
    scratch = getattr(_LOCAL, "scratch", None)
    if scratch is None:
        scratch = _LOCAL.scratch = {}
    _forget_inference(scratch)
    return scratch


def _holds_inference(value: Any) -> bool:
    """Whether a scratch entry (a tensor, or a list/tuple of them) has an inference tensor."""
    if isinstance(value, torch.Tensor):
        return value.is_inference()
    if isinstance(value, list | tuple):
        return any(_holds_inference(v) for v in value)
    return False


def _forget_inference(scratch: dict[str, Any]) -> None:
    """Before the calling thread uses its kept scratch dict: inside inference mode, note
    that it may get inference tensors (buffers made there); outside, after such a use,
    forget the entries holding them (they cannot be written in place outside inference
    mode, so they are made anew at their next use)."""
    if torch.is_inference_mode_enabled():
        _LOCAL.inference_scratch = True
    elif getattr(_LOCAL, "inference_scratch", False):
        _LOCAL.inference_scratch = False
        for key in [k for k, v in scratch.items() if _holds_inference(v)]:
            del scratch[key]


def scratch_tensor(
    scratch: dict[str, Any], key: str, numel: int, dtype: torch.dtype, device: torch.device
) -> torch.Tensor:
    """A 1-D buffer of at least ``numel`` elements kept in ``scratch[key]`` (made anew
    where it is missing, too small, or of another dtype or device, and where it was made
    inside ``torch.inference_mode()`` and is now asked for outside it: an inference
    tensor cannot be written there; one made outside serves inside too)."""
    buf = scratch.get(key)
    if (
        buf is None
        or buf.numel() < numel
        or buf.dtype != dtype
        or buf.device != device
        or (buf.is_inference() and not torch.is_inference_mode_enabled())
    ):
        buf = scratch[key] = torch.empty(numel, dtype=dtype, device=device)
    return buf


def _run_meanwhile(fn: Callable[[], None]) -> None:
    """``fn()`` on the calling thread marked as inside a ``meanwhile`` (so that
    :func:`run_blocks` inside it runs its blocks inline, as on a worker: the workers
    and the pool's lock are this call's), the mark reset afterwards, an error too."""
    before = _in_meanwhile()
    _LOCAL.meanwhile = True
    try:
        fn()
    finally:
        _LOCAL.meanwhile = before


def _in_meanwhile() -> bool:
    """True while the calling thread runs the ``meanwhile`` of a shared call."""
    return getattr(_LOCAL, "meanwhile", False)


def _as_worker(job: Callable[[dict[str, Any]], None]) -> None:
    """``job(scratch)`` on the calling thread as if it were a worker: one torch thread
    (restored by :func:`run_blocks`), nested calls inline, its :func:`thread_scratch`."""
    torch.set_num_threads(1)
    _LOCAL.worker = True
    try:
        job(thread_scratch())
    finally:
        _LOCAL.worker = False


def _serve(tasks: queue.SimpleQueue) -> None:
    """A worker's loop: run the jobs it is given, report each one's error or None."""
    torch.set_num_threads(1)  # this thread's OpenMP team and MKL only
    _LOCAL.worker = True
    scratch = thread_scratch()
    while True:
        job, done, inference = tasks.get()
        try:
            if inference:  # the caller's mode (a thread-local setting)
                with torch.inference_mode():
                    _forget_inference(scratch)
                    job(scratch)
            else:
                _forget_inference(scratch)
                job(scratch)
        except BaseException as exc:  # noqa: BLE001 - re-raised on the caller's thread
            done.put(exc)
        else:
            done.put(None)


_POOL = _Pool()


def in_worker() -> bool:
    """True on one of the worker threads (work there runs inline, not nested)."""
    return getattr(_LOCAL, "worker", False)


def n_workers(on_cpu: bool, n_blocks: int, threads: int | None = None) -> int:
    """How many workers :func:`run_blocks` would use for ``n_blocks`` blocks (>= 1);
    ``threads``: the threads to share them among (default ``torch.get_num_threads()``).
    1 on a worker and inside the ``meanwhile`` of a call whose blocks are shared."""
    if not (on_cpu and THREADED) or in_worker() or _in_meanwhile():
        return 1
    threads = torch.get_num_threads() if threads is None else threads
    return max(1, min(threads, n_blocks))


@contextlib.contextmanager
def caller_on_one_thread(on_cpu: bool) -> Iterator[int]:
    """Run the calling thread's own torch operations on one thread meanwhile.

    Yields the torch thread count it had (the workers to share blocks among, for
    :func:`run_blocks`'s ``threads``), and restores it on exit. The small operations a
    caller runs between its blocks of work (row scalars, a model's posterior) then
    never wait for a team of OpenMP threads either. A no-op (yielding the count as it
    is) off CPU, with one thread, on a worker, or with :data:`THREADED` off.
    """
    n = torch.get_num_threads()
    if not (on_cpu and THREADED) or n <= 1 or in_worker():
        yield n
        return
    torch.set_num_threads(1)
    try:
        yield n
    finally:
        torch.set_num_threads(n)


def run_blocks(
    n_blocks: int,
    work: Callable[[int, dict[str, Any]], None],
    on_cpu: bool,
    threads: int | None = None,
    meanwhile: Callable[[], None] | None = None,
) -> None:
    """Call ``work(block, scratch)`` for ``block = 0 .. n_blocks - 1``.

    On CPU with several threads (``threads``, default ``torch.get_num_threads()``; not
    already on a worker) the blocks are handed out, as they come, to that many
    threads, each running its torch operations on one thread: ``threads − 1`` workers
    and the calling thread, which joins them once ``meanwhile()`` (if given) is done;
    else ``meanwhile()`` runs first and then the blocks in order on the calling thread.
    ``meanwhile`` is for what later steps of the blocks wait for; where the blocks are
    shared, a ``run_blocks`` call inside it runs its blocks in order on the calling
    thread, as on a worker (the workers are busy with this call's blocks).
    ``scratch`` is a dict that ``work`` may keep buffers in, under a key of its own:
    per thread and kept between calls (:func:`thread_scratch`) where the blocks are
    shared, fresh for each call where they run in order. ``work`` must only write
    disjoint outputs per block. The caller's torch thread count is restored afterwards.
    """
    n = n_workers(on_cpu, n_blocks, threads)
    if n <= 1:
        if meanwhile is not None:
            meanwhile()
        scratch: dict[str, Any] = {}
        for b in range(n_blocks):
            work(b, scratch)
        return
    n_threads = torch.get_num_threads()
    blocks = iter(range(n_blocks))
    lock = threading.Lock()
    failed: list[bool] = []

    def job(scratch: dict[str, Any]) -> None:
        while not failed:
            with lock:
                b = next(blocks, None)
            if b is None:
                return
            try:
                work(b, scratch)
            except BaseException:
                failed.append(True)
                raise

    try:
        _POOL.run(n, job, meanwhile)
    finally:
        torch.set_num_threads(n_threads)
