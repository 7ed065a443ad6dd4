"""BLAS threads, limited in every BLAS library a run uses, not only in those loaded so far.

``threadpoolctl`` limits the libraries already loaded. numpy and scipy's
wheels each bring their own OpenBLAS (scipy's is loaded with ``scipy.linalg``),
and a library loaded after the limit starts one thread per core. A process
that limits its threads before importing either (a forkserver worker, whose
``__main__`` is ``pytest``'s or the CLI's) therefore used two threads in each
library, and two such workers on two cores fought over them.
"""
from __future__ import annotations

from pathlib import Path

from threadpoolctl import threadpool_limits


def load_blas() -> None:
    """Load numpy's and scipy's BLAS, so that a limit set now covers both."""
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401


def blas_threads(n: int) -> threadpool_limits:
    """Limit every BLAS of this process to ``n`` threads; as a context manager, only inside it."""
    load_blas()
    return threadpool_limits(limits=n)


def threads_in_use() -> dict[str, int]:
    """Each BLAS library numpy and scipy use (loaded first, if not yet), and its threads."""
    from threadpoolctl import threadpool_info

    load_blas()
    return {Path(lib["filepath"]).name: lib["num_threads"] for lib in threadpool_info()
            if lib["user_api"] == "blas"}
