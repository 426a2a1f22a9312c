"""Warp set-up shared by every module that launches kernels (CPU device by default), and the
tape that is recording.
"""

from __future__ import annotations

import functools
import os
import sys
import tempfile

import warp as wp

_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"


@functools.cache
def init() -> str:
    """Initialise Warp once, quietly; returns the device name (``O2G_DEVICE``, default cpu).

    On machines without a GPU, Warp's native library prints a CUDA-driver warning on every
    start; that one line is dropped, anything else it prints is passed on.
    """
    wp.config.log_level = wp.LOG_WARNING  # type: ignore[attr-defined]
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as cap:
        os.dup2(cap.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        cap.seek(0)
        text = cap.read().decode("utf-8", "replace")
    rest = "".join(line for line in text.splitlines(True) if _NO_DRIVER not in line)
    if rest:
        sys.stderr.write(rest)
    return os.environ.get("O2G_DEVICE", "cpu")


def device() -> str:
    """The Warp device kernels run on."""
    return init()


def active_tape() -> wp.Tape | None:
    """The ``wp.Tape`` currently recording (entered with ``with tape:``), or ``None``."""
    ctx = getattr(getattr(wp, "_src", None), "context", None) or getattr(wp, "context", None)
    return getattr(getattr(ctx, "runtime", None), "tape", None)
