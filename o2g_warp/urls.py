"""File URLs for the tile engine: the one place that builds and parses them.

Local paths become ``file://`` URLs with every byte that is not safe in a URL
percent-encoded (spaces, ``#``, ``%``, non-ASCII), and such URLs are decoded back to the
exact path, without handing them to fsspec's own URL parsing (which neither decodes
percent escapes nor leaves ``::`` alone). URLs of other filesystems (``s3://``, ``gcs://``,
a plain path) are passed to fsspec as they are.
"""

from __future__ import annotations

import os
from urllib.parse import quote, unquote

import fsspec
from fsspec.implementations.local import LocalFileSystem

_FILE = "file://"


def path_to_url(path: str | os.PathLike[str]) -> str:
    """The ``file://`` URL of a local path (made absolute, symlinks not resolved).

    Args:
        path: Any local path.

    Returns:
        ``file:///...`` with the path's UTF-8 bytes percent-encoded where needed.
    """
    return _FILE + quote(os.fsencode(os.path.abspath(os.fspath(path))), safe="/")


def join_url(base: str, *names: str) -> str:
    """``base`` with path components appended (encoded when ``base`` is a file URL).

    Args:
        base: Folder URL.
        names: Components, each one file or folder name.

    Returns:
        The joined URL.
    """
    if base.startswith(_FILE):
        names = tuple(quote(os.fsencode(n), safe="") for n in names)
    return "/".join([base.rstrip("/"), *names])


def url_to_fs(url: str) -> tuple[fsspec.AbstractFileSystem, str]:
    """The filesystem and the path on it that ``url`` names.

    Args:
        url: A URL from :func:`path_to_url` or :func:`join_url`, another fsspec URL, or a
            plain local path.

    Returns:
        ``(filesystem, path)``; for ``file://`` URLs the decoded local path.
    """
    if url.startswith(_FILE):
        return LocalFileSystem(), url_to_path(url)
    if "://" not in url:
        return LocalFileSystem(), url
    fs, path = fsspec.core.url_to_fs(url)
    return fs, path


def url_to_path(url: str) -> str:
    """The local path of a ``file://`` URL built by :func:`path_to_url`.

    Args:
        url: ``file:///...`` URL (a ``file://localhost/...`` host part is accepted).

    Returns:
        The decoded absolute path.

    Raises:
        ValueError: ``url`` is not a local file URL.
    """
    if not url.startswith(_FILE):
        raise ValueError(f"not a file URL: {url!r}")
    rest = url[len(_FILE):]
    if rest.startswith("localhost/"):
        rest = rest[len("localhost"):]
    if not rest.startswith("/"):
        raise ValueError(f"file URL with a remote host: {url!r}")
    return unquote(rest, errors="surrogateescape")


def is_local(fs: fsspec.AbstractFileSystem) -> bool:
    """Whether ``fs`` is this machine's filesystem."""
    return isinstance(fs, LocalFileSystem)
