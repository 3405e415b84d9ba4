"""One BLAS thread for the computations whose numbers must not depend on where they run.

OpenBLAS splits some reductions (dot products, matrix-vector products over long vectors)
between its threads, so their last bits depend on the thread count; Dask's workers run
with one BLAS thread (its nanny sets ``OPENBLAS_NUM_THREADS=1``), the client process
with as many as there are cores. The closeness queries, which a distributed run sends to
workers, therefore run with one BLAS thread everywhere, in-process too, so that their
numbers are identical wherever they run (docs/distributed.md).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

from threadpoolctl import threadpool_limits

__all__ = ["one_blas_thread"]

F = TypeVar("F", bound=Callable[..., Any])


def one_blas_thread(fn: F) -> F:
    """``fn`` run with every loaded BLAS library limited to one thread."""

    @functools.wraps(fn)
    def pinned(*args: Any, **kwargs: Any) -> Any:
        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)

    return pinned  # type: ignore[return-value]
