"""Library work with few intra-op threads, without touching the caller's settings.

Torch parallelizes elementwise CPU kernels over OpenMP threads from a few thousand elements
up (``logsigmoid`` even for a handful).  When other processes keep the cores busy, those
threads wait for each other and a session runs 10-60x slower than on one thread
(``docs/DESIGN.md``, "Threads on a shared machine").  With torch's OpenMP backend the
thread count is a per-thread setting, so :func:`run_with_threads` runs the work in a
private thread that asks for ``num_threads`` and leaves the caller's threads as they were.
With another backend (where the setting is process-wide) the work runs in the caller's
thread with the caller's settings.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from typing import TypeVar

import torch

__all__ = ["per_thread_setting", "run_with_threads"]

R = TypeVar("R")


@functools.cache
def per_thread_setting() -> bool:
    """Whether ``torch.set_num_threads`` only affects the calling thread (OpenMP)."""
    return "parallel backend: OpenMP" in torch.__config__.parallel_info()


def run_with_threads(num_threads: int | None, fn: Callable[..., R], *args, **kwargs) -> R:
    """``fn(*args, **kwargs)`` with at most ``num_threads`` intra-op threads (``None``: the
    caller's setting).  Exceptions are re-raised in the caller's thread."""
    if num_threads is None or not per_thread_setting() or (
            torch.get_num_threads() <= num_threads):
        return fn(*args, **kwargs)
    out: dict[str, object] = {}

    def target():
        torch.set_num_threads(num_threads)
        try:
            out["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
            out["error"] = exc

    worker = threading.Thread(target=target, name="rimeo-worker", daemon=True)
    worker.start()
    worker.join()
    if "error" in out:
        raise out["error"]
    return out["value"]  # type: ignore[return-value]
