"""One BLAS thread per process for the data pipeline's CPU-bound work (conversion, validation).

Those jobs run one process per core. numpy's OpenBLAS starts its own thread per core and, after every threaded
call (the projection's (3, 3) @ (3, N) product is one), keeps them spinning in ``sched_yield`` for a while:
measured on the nuScenes bench, a worker used 24 ms of CPU per frame for 12 ms of wall time, the spinning half
in system time, and with one worker per core those threads steal the other workers' cores. The products here
are a few rows by many columns, which one thread computes as fast, and split over columns they give the same
bits either way, so outputs do not depend on it.
"""

from __future__ import annotations

from contextlib import contextmanager


@contextmanager
def one_blas_thread():
    """Limit BLAS (OpenBLAS, MKL, BLIS) to one thread inside the block; workers forked inside inherit it."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield
