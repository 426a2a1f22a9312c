"""Atomic file writes: write to a temporary file beside the target, then rename.

A stage interrupted half-way leaves either the old file or no file, never a partial one.
Deleting and replacing go through :func:`remove`, which never follows a symbolic link: a
link in the way is removed as a link and what it points to is left alone.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import stat
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

NPY_READ_LOCK = threading.Lock()
"""Held while a thread reads ``.npy``/``.npz`` arrays that tasks in other threads may read
at the same time: numpy parses each array's header with ``ast.literal_eval``, and CPython
3.11's AST constructor is not safe to run in two threads at once (it can raise
``SystemError: AST constructor recursion depth mismatch``)."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def remove(path: str | os.PathLike[str]) -> None:
    """Delete a file, a folder tree or a symbolic link, never following a link.

    A link (to a file or a folder) is unlinked; its target is not touched. Links inside a
    deleted folder are unlinked the same way. A missing path is not an error.

    Args:
        path: What to delete.
    """
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return
    if stat.S_ISDIR(mode):
        shutil.rmtree(path)
    else:
        os.unlink(path)


def _commit(tmp: Path, target: Path) -> None:
    """Give ``tmp`` the usual permissions and rename it onto ``target`` (a link at
    ``target`` is replaced, not followed).
    """
    os.chmod(tmp, (0o777 if tmp.is_dir() else 0o666) & ~_umask())
    os.replace(tmp, target)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto ``path`` on success.

    The temporary name keeps the target's suffix so that writers which dispatch on
    the extension (PIL, trimesh, pxr) still work.

    Args:
        path: Final file path. Its parent folder is created if missing.

    Yields:
        The temporary path to write to.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=f".tmp{target.suffix}",
                               dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        _commit(tmp_path, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


_KEPT: set[Path] = set()


def keep_on_replace(path: str | os.PathLike[str]) -> None:
    """Carry the file ``path`` over when :func:`atomic_dir` replaces the folder it lies in
    (a stage's log, appended to while the stage replaces its folder).

    Args:
        path: The file; it need not exist yet.
    """
    _KEPT.add(Path(os.path.abspath(path)))


def release_on_replace(path: str | os.PathLike[str]) -> None:
    """Undo :func:`keep_on_replace`."""
    _KEPT.discard(Path(os.path.abspath(path)))


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary folder; on success it replaces ``path`` as a whole.

    A symbolic link at ``path`` is replaced by the folder; the link's target is not
    touched. Files registered with :func:`keep_on_replace` directly in ``path`` move into
    the new folder.

    Args:
        path: Final folder path.

    Yields:
        The temporary folder to fill.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    try:
        yield tmp
        old = target.with_name(f".{target.name}.old")
        remove(old)
        if os.path.lexists(target):
            if target.is_dir() and not target.is_symlink():
                here = Path(os.path.abspath(target))
                for kept in _KEPT:
                    if kept.parent == here and kept.is_file() and not kept.is_symlink() \
                            and not os.path.lexists(tmp / kept.name):
                        os.replace(kept, tmp / kept.name)
            os.replace(target, old)
            _commit(tmp, target)
            remove(old)
        else:
            _commit(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write UTF-8 text atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write bytes atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as indented JSON atomically (NumPy arrays become lists)."""
    write_text(path, json.dumps(obj, indent=2, default=_json_default, allow_nan=False) + "\n")


def save_npy(path: str | os.PathLike[str], array: np.ndarray) -> None:
    """Save one array as ``.npy`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, np.asarray(array))


def save_npz(path: str | os.PathLike[str], **arrays: np.ndarray) -> None:
    """Save arrays as a compressed ``.npz`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)  # type: ignore[arg-type]


def save_npz_raw(path: str | os.PathLike[str], **arrays: np.ndarray) -> None:
    """Save arrays as an uncompressed ``.npz`` atomically (gigabytes of float state, which
    compress poorly and slowly).
    """
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)  # type: ignore[arg-type]


def load_keyed_npz(path: str | os.PathLike[str], key: str) -> dict[str, np.ndarray] | None:
    """All arrays of an ``.npz`` resume file whose ``key`` array equals ``key``; None when
    the file is missing, unreadable or carries another key (then the work is redone).
    """
    if not os.path.isfile(path):
        return None
    try:
        with NPY_READ_LOCK, np.load(path) as z:
            if str(z["key"]) != key:
                return None
            return {name: z[name] for name in z.files}
    except (OSError, KeyError, ValueError):
        return None


def save_image(path: str | os.PathLike[str], image: np.ndarray) -> None:
    """Save an image atomically; the format follows the suffix.

    Args:
        path: Target path (``.png``, ``.jpg``, ``.tif``).
        image: (H, W) or (H, W, 3|4) array; float in [0, 1] is scaled to uint8,
            uint8 and uint16 are written as they are.
    """
    from PIL import Image

    arr = np.asarray(image)
    if arr.dtype.kind == "f":
        arr = (np.clip(np.nan_to_num(arr), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    with atomic_path(path) as tmp:
        Image.fromarray(arr).save(tmp)
