"""Small I/O helpers every stage shares: atomic file writes (temp name, then rename)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success rename it onto `path`, on error delete it.

    Use for writers that need a file name (Open3D, rosbags):
        with atomic_path("map.ply") as tmp: o3d.io.write_point_cloud(str(tmp), pcd)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sfx = suffix if suffix is not None else path.suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{sfx}", dir=path.parent)
    os.close(fd)
    os.unlink(tmp)  # writers such as rosbags refuse to overwrite an existing file
    tmp_p = Path(tmp)
    try:
        yield tmp_p
        if not tmp_p.exists():
            raise FileNotFoundError(f"writer produced no file for {path}")
        os.replace(tmp_p, path)
    except BaseException:
        if tmp_p.is_dir():
            import shutil

            shutil.rmtree(tmp_p, ignore_errors=True)
        elif tmp_p.exists():
            tmp_p.unlink()
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
