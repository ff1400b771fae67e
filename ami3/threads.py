"""CPU thread control, the one place for it: torch's intra-op threads and the BLAS/OpenMP
pools (threadpoolctl). Standard library at import; torch is touched only when loaded."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager


def set_torch_threads(n: int | None) -> int | None:
    """Pin torch's intra-op threads to ``n`` (when torch is loaded), so reductions run in
    the same order on every engine; returns the previous number (None without torch)."""
    torch = sys.modules.get("torch")
    if torch is None or n is None:
        return None
    before = torch.get_num_threads()
    if before != n:
        torch.set_num_threads(int(n))
    return before


@contextmanager
def cpu_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads (when torch is loaded) and ``n``
    BLAS/OpenMP threads, then restore both (``n`` None or 0: leave them as they are).

    The numerics are many small tensor and matrix operations; on a shared or small
    machine one thread per process is fastest (several threads spin against each other:
    a 157 x 157 Cholesky solve took 44 ms on 2 BLAS threads, 1 ms on one).
    """
    if not n:
        yield
        return
    from threadpoolctl import threadpool_limits

    before = set_torch_threads(int(n))
    try:
        with threadpool_limits(limits=int(n)):
            yield
    finally:
        if before is not None:
            set_torch_threads(before)
