"""Process-wide settings the perception path needs on a small CPU, applied by the product itself.

``configure_runtime(threads)`` is called by :func:`companion.perception.build_perception` (so
``companion run``, ``sim``, ``replay``, ``eval`` and ``bench`` all get it, with no environment
variable to set) and returns what it applied; ``companion bench`` records that dict.

* glibc's allocator: no ``mmap`` for large blocks and no trimming of the heap (the equivalent of
  ``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=...``): the per-frame feature maps and image copies
  (MBs each) are then reused from the heap instead of being mapped, page-faulted and unmapped on
  every frame.  Skipped (and said so) on another C library, or when the environment variables
  already set them.
* torch: ``threads`` intra-op threads (the profile's ``perception.threads``; 0 = torch's default)
  and ONE inter-op thread: the detector runs its two backbone passes and the proposals in its own
  threads, so torch's own pools would only compete for the same cores.
* OpenCV: its parallel-for pool limited the same way (``cv2.setNumThreads``): the proposals run in a
  worker thread next to the backbone, and OpenCV's helper threads would preempt both.
"""

from __future__ import annotations

import ctypes
import os
import threading

# mallopt parameter numbers (glibc's malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
TRIM_THRESHOLD_BYTES = 1 << 30  # never give heap back to the OS in practice (the process is long-lived)

_lock = threading.Lock()
_applied: dict = {}


def _glibc():
    try:
        libc = ctypes.CDLL(None)
        ver = libc.gnu_get_libc_version
    except (OSError, AttributeError):
        return None, None
    ver.restype = ctypes.c_char_p
    return libc, ver().decode()


def _allocator() -> dict:
    libc, ver = _glibc()
    if libc is None:
        return {"allocator": "not glibc: left as is"}
    out = {"allocator": f"glibc {ver}"}
    if "MALLOC_MMAP_MAX_" in os.environ or "MALLOC_TRIM_THRESHOLD_" in os.environ:
        out["mallopt"] = "left to the MALLOC_* environment variables"
        return out
    ok_mmap = libc.mallopt(M_MMAP_MAX, 0) == 1
    ok_trim = libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    out["mallopt"] = {"M_MMAP_MAX": 0 if ok_mmap else "refused",
                      "M_TRIM_THRESHOLD": TRIM_THRESHOLD_BYTES if ok_trim else "refused"}
    return out


def configure_runtime(threads: int = 0) -> dict:
    """Apply the settings above (the allocator and inter-op threads once per process, the thread
    counts on every call) and return everything applied so far."""
    import cv2
    import torch

    with _lock:
        if "allocator" not in _applied:
            _applied.update(_allocator())
        if "torch_interop_threads" not in _applied:
            try:
                torch.set_num_interop_threads(1)
            except RuntimeError:  # already started by someone else: keep what it has
                pass
            _applied["torch_interop_threads"] = torch.get_num_interop_threads()
        if threads > 0:
            torch.set_num_threads(int(threads))
            cv2.setNumThreads(int(threads))
        _applied["torch_threads"] = torch.get_num_threads()
        _applied["opencv_threads"] = cv2.getNumThreads()
        return dict(_applied)


def applied() -> dict:
    """What :func:`configure_runtime` has applied in this process ({} if it has not run)."""
    with _lock:
        return dict(_applied)
