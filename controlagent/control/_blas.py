"""One BLAS thread while the evaluator runs, and only then.

The evaluator solves many tiny eigenvalue problems (``np.roots`` of degree 2-12); on
some machines a threaded OpenBLAS runs those several times slower than a single
thread. Pinning the whole process at import time would also slow the user's own numpy
work, so the pin is a context: entered by :func:`controlagent.control.evaluator.measure` and the
design loop, restored when the outermost one leaves. BLAS limits are process-wide, so
while it is held other threads of the process get one BLAS thread too.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from typing import Any

_lock = threading.Lock()
_depth = 0
_controller: Any = None
_limiter: Any = None


@contextlib.contextmanager
def single_thread_blas() -> Iterator[None]:
    """Limit BLAS to one thread inside the block; reentrant and thread-safe.

    >>> from threadpoolctl import threadpool_info
    >>> before = threadpool_info()
    >>> with single_thread_blas():
    ...     assert all(i["num_threads"] == 1 for i in threadpool_info() if i["user_api"] == "blas")
    >>> threadpool_info() == before
    True
    """
    global _depth, _controller, _limiter
    with _lock:
        if _depth == 0:
            if _controller is None:  # built once, on first use, after the evaluator's scipy has loaded its BLAS
                import scipy.optimize  # noqa: F401
                from threadpoolctl import ThreadpoolController

                _controller = ThreadpoolController()
            _limiter = _controller.limit(limits=1, user_api="blas")
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                _limiter.restore_original_limits()
                _limiter = None
