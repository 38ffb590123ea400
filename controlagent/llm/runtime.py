"""llama.cpp runtime settings: how it is imported, how many threads, which buffer types.

Two machine-level problems are handled here, once, for every way controlagent loads
llama.cpp (the in-process backend and ``python -m controlagent.llm.serve``):

* OpenMP spin-waiting: llama.cpp's CPU threads meet at a barrier after every graph
  node, and GNU OpenMP spins 300,000 times at each before sleeping. When another busy
  process (on a 2-core machine, any test run beside us) preempts one of our threads,
  the other spins through its time slice at every barrier: we measured generation
  falling from ~80 to under 1 token/s. Sleeping at once (``OMP_WAIT_POLICY=PASSIVE``)
  fixes that but costs 3x on an idle machine (futex wake-ups at every barrier). A short
  spin, ``GOMP_SPINCOUNT=1000``, keeps ~95% of the idle speed and stays usable under
  load, so llama_cpp is imported with it unless the user set either variable.
* AMX kernels: llama.cpp's AMX matrix code crashes with SIGSEGV on the first
  multi-token batch on virtual machines that report AMX but do not let processes use
  it (the machines this project is tested on), see :func:`extra_buffers_enabled`.

It also filters llama.cpp's log: llama-cpp-python 0.3.x maps ggml's log levels with an
older numbering, so every warning (a LoRA tensor falling back to another buffer, a
vocabulary-only context) reached the user's terminal as an error. Only errors pass now;
``CONTROLAGENT_LLAMA_LOG=1`` shows everything.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

EXTRA_BUFFERS_ENV = "CONTROLAGENT_LLAMA_EXTRA_BUFFERS"
LOG_ENV = "CONTROLAGENT_LLAMA_LOG"
SPIN_COUNT = "1000"
LOG_ERROR, LOG_CONT = 4, 5  # ggml_log_level: NONE 0, DEBUG 1, INFO 2, WARN 3, ERROR 4, CONT 5
_log_callback: Any = None  # kept alive: llama.cpp holds only the C pointer


def import_llama_cpp() -> Any:
    """Import llama_cpp with a short OpenMP spin (unless the user chose a wait policy).

    Every import of llama_cpp in controlagent goes through here: the setting is read
    once, when llama_cpp loads the OpenMP runtime.
    """
    if "OMP_WAIT_POLICY" not in os.environ:
        os.environ.setdefault("GOMP_SPINCOUNT", SPIN_COUNT)
    import llama_cpp

    _filter_log(llama_cpp)
    return llama_cpp


def _filter_log(llama_cpp: Any) -> None:
    """Route llama.cpp's log to stderr, errors only (all of it with ``CONTROLAGENT_LLAMA_LOG=1``)."""
    global _log_callback
    if _log_callback is not None:
        return
    last = [0]

    @llama_cpp.llama_log_callback
    def callback(level: int, text: bytes, user_data: Any) -> None:
        if level != LOG_CONT:  # a continuation line belongs to the message before it
            last[0] = level
        if last[0] == LOG_ERROR or os.environ.get(LOG_ENV) == "1":
            sys.stderr.write(text.decode("utf-8", errors="replace"))
            sys.stderr.flush()

    llama_cpp.llama_log_set(callback, ctypes.c_void_p(0))
    _log_callback = callback


def physical_cores() -> int:
    """Physical CPU cores available to this process (hyper-threads slow llama.cpp down)."""
    try:
        available = len(os.sched_getaffinity(0))
    except AttributeError:
        available = os.cpu_count() or 1
    cores: set[tuple[str, str]] = set()
    with contextlib.suppress(OSError):
        physical = ""
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "physical id":
                physical = value.strip()
            elif key.strip() == "core id":
                cores.add((physical, value.strip()))
    return max(1, min(len(cores) or available, available))


def free_cores() -> int:
    """Threads for llama.cpp when none are configured: the physical cores not already busy.

    A llama.cpp thread that shares its core with another busy process stalls its partners
    at every synchronisation, so on a loaded machine fewer threads decode faster (measured
    on 2 cores at load 2-3: 4.3 s per call with 2 threads, 1.1 s with 1). The busy share is
    the one-minute load average, rounded down; at least one thread.
    """
    cores = physical_cores()
    try:
        busy = int(os.getloadavg()[0])
    except (AttributeError, OSError):
        busy = 0
    return max(1, cores - min(busy, cores))


def extra_buffers_enabled() -> bool:
    """Whether llama.cpp may use its extra weight buffer types (repacking, AMX).

    They are off on CPUs reporting AMX, since the AMX kernels are among them and crash
    where AMX is advertised but unusable; ``CONTROLAGENT_LLAMA_EXTRA_BUFFERS=1`` turns
    them back on, ``=0`` turns them off everywhere.
    """
    setting = os.environ.get(EXTRA_BUFFERS_ENV, "auto").strip().lower()
    if setting in ("0", "1"):
        return setting == "1"
    return b"AMX_INT8 = 1" not in import_llama_cpp().llama_print_system_info()


_params_lock = threading.Lock()


@contextlib.contextmanager
def model_loading(extra_buffers: bool | None = None) -> Iterator[None]:
    """Context in which ``llama_cpp.Llama(...)`` loads with our buffer-type choice.

    ``Llama`` does not expose llama.cpp's ``use_extra_bufts`` model parameter, so while
    the context is open its source of default parameters is wrapped to set it.
    """
    low_level = import_llama_cpp().llama_cpp
    enabled = extra_buffers_enabled() if extra_buffers is None else extra_buffers
    with _params_lock:
        original = low_level.llama_model_default_params

        def default_params() -> Any:
            params = original()
            params.use_extra_bufts = enabled
            return params

        low_level.llama_model_default_params = default_params
        try:
            yield
        finally:
            low_level.llama_model_default_params = original
