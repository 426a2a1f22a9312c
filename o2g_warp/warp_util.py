"""Warp set-up shared by every module that launches kernels (CPU device by default)."""

from __future__ import annotations

import functools
import os

import warp as wp


@functools.cache
def init() -> str:
    """Initialise Warp once, quietly; returns the device name (``O2G_DEVICE``, default cpu)."""
    wp.config.quiet = True  # type: ignore[attr-defined]
    wp.init()
    return os.environ.get("O2G_DEVICE", "cpu")


def device() -> str:
    """The Warp device kernels run on."""
    return init()
