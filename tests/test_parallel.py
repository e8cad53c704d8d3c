"""arl_wrappers._parallel: blocks shared among worker threads and the calling thread."""

from __future__ import annotations

import threading

import pytest
import torch

from arl_wrappers import _parallel


def test_every_block_runs_once_on_at_most_n_threads_the_caller_among_them(two_threads) -> None:
    seen: list[tuple[int, int, int, bool]] = []
    lock = threading.Lock()
    order: list[str] = []

    def work(b: int, scratch: dict) -> None:
        with lock:
            seen.append((b, threading.get_ident(), torch.get_num_threads(), _parallel.in_worker()))

    def meanwhile() -> None:
        order.append("meanwhile")
        assert not _parallel.in_worker()

    _parallel.run_blocks(40, work, True, 2, meanwhile=meanwhile)
    assert sorted(b for b, *_ in seen) == list(range(40))
    idents = {t for _, t, _, _ in seen}
    assert len(idents) <= 2
    assert all(n == 1 and w for _, _, n, w in seen)  # one torch thread, as a worker
    assert order == ["meanwhile"]
    assert torch.get_num_threads() == 2 and not _parallel.in_worker()
    # the caller takes blocks too once its own part is done: over many calls it does
    caller = threading.get_ident()
    for _ in range(20):
        seen.clear()
        _parallel.run_blocks(40, work, True, 2)
        if caller in {t for _, t, _, _ in seen}:
            break
    assert caller in {t for _, t, _, _ in seen}


def test_errors_are_raised_on_the_caller_and_the_pool_stays_usable(two_threads) -> None:
    def bad(b: int, scratch: dict) -> None:
        if b == 3:
            raise ValueError("block 3")

    with pytest.raises(ValueError, match="block 3"):
        _parallel.run_blocks(8, bad, True, 2)

    def bad_meanwhile() -> None:
        raise KeyError("meanwhile")

    done: list[int] = []
    with pytest.raises(KeyError, match="meanwhile"):
        _parallel.run_blocks(4, lambda b, s: done.append(b), True, 2, meanwhile=bad_meanwhile)
    assert torch.get_num_threads() == 2 and not _parallel.in_worker()
    out: list[int] = []
    _parallel.run_blocks(5, lambda b, s: out.append(b), True, 2)
    assert sorted(out) == list(range(5))


def test_nested_calls_run_inline_and_scratch_is_kept_per_thread(two_threads) -> None:
    inner: list[tuple[int, int]] = []
    lock = threading.Lock()
    buffers: dict[int, int] = {}

    def work(b: int, scratch: dict) -> None:
        buf = _parallel.scratch_tensor(scratch, "t", 16, torch.float64, torch.device("cpu"))
        with lock:
            ptr = buffers.setdefault(threading.get_ident(), buf.data_ptr())
            assert ptr == buf.data_ptr()  # the same buffer for every block of a thread
        assert scratch is _parallel.thread_scratch()

        def sub(c: int, s: dict) -> None:
            with lock:
                inner.append((b, c))

        _parallel.run_blocks(3, sub, True, 2)  # on a worker: inline, no deadlock

    for _ in range(2):
        _parallel.run_blocks(6, work, True, 2)
    assert sorted(inner) == sorted([(b, c) for b in range(6) for c in range(3)] * 2)
    bigger = _parallel.scratch_tensor({"t": torch.empty(4)}, "t", 8, torch.float64, "cpu")
    assert bigger.numel() == 8 and bigger.dtype == torch.float64
