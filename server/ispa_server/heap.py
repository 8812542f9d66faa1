"""Giving freed heap back to the operating system (glibc only)."""

from __future__ import annotations

import ctypes
from typing import Any


def trim_heap() -> bool:
    """Give freed heap back to the OS (glibc ``malloc_trim``); False where unavailable.

    A closed session's OpenGL context and scene are freed into glibc's per-thread
    arenas, which keep them: without this, RSS after a churn of sessions stays near
    its peak (measured: 840 MB left after closing 50 renderers, 216 MB after a trim;
    docs/performance.md). The container also sets ``MALLOC_ARENA_MAX=2``.
    """
    global _libc  # noqa: PLW0603 (one handle per process, loaded on first use)
    if _libc is None:
        try:
            _libc = ctypes.CDLL("libc.so.6")
            _libc.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _libc = False
    if _libc is False:
        return False
    _libc.malloc_trim(0)
    return True


_libc: Any = None
