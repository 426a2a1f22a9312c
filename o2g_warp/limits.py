"""What this machine can hold: the bounds that readers and config checks refuse beyond.

Inputs are checked against these before anything is allocated for them, so that a file
whose header claims a huge size, or a setting that would need more memory than the
machine has, ends in one clear error instead of a crash, a swap storm or a hang.
"""

from __future__ import annotations

import os

BYTES_PER_DECODED_PIXEL = 64
"""Working memory per image pixel a reader allows for: the decoded pixels plus float32 RGB
copies (12 bytes each) made by the stages."""


def machine_memory_bytes() -> int:
    """Physical memory of this machine (bytes; ``os.sysconf``, 2**40 where unknown)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 2**40


def max_decoded_pixels() -> int:
    """Largest image (pixels) a reader decodes: memory / :data:`BYTES_PER_DECODED_PIXEL`."""
    return machine_memory_bytes() // BYTES_PER_DECODED_PIXEL


def human_bytes(n: float) -> str:
    """``n`` bytes as a short text (``1.5 GiB``)."""
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n:.0f} B"
