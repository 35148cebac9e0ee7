"""Writing output files so that a failed write leaves nothing behind.

A command that dies half-way (disk full, a file-size limit, Ctrl-C) must not leave a half file
that a later step reads as data, nor destroy the good file it was replacing: every output is
written to a scratch file beside it and renamed over it only once complete (a rename within one
directory is atomic).
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def written_whole(path: str | os.PathLike) -> Iterator[Path]:
    """A scratch path beside `path` (same suffix, so writers that go by it still do); renamed over
    `path` when the block ends without an exception, removed when it raises."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a directory; give a file name")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"directory {path.parent} does not exist")
    scratch = path.with_name(f".{path.stem}.{os.getpid()}.partial{path.suffix}")
    try:
        yield scratch
        if not scratch.exists():
            raise OSError(f"nothing was written to {path}")
        fsync_path(scratch)          # the data on disk before the name points at it (power loss)
        os.replace(scratch, path)
        fsync_path(path.parent)      # and the rename itself
    finally:
        try:
            scratch.unlink()
        except FileNotFoundError:
            pass


def fsync_path(path: Path) -> None:
    """Flush a file (or a directory entry) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:
        pass   # some filesystems cannot fsync a directory; the rename is still atomic
    finally:
        os.close(fd)
