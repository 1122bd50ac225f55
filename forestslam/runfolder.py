"""Output folders that are complete or absent: every command that writes a folder of results
(run, synth, ablate, leaderboard, match-eval, eval) writes it through `output_folder`.

The results are written into a hidden sibling `.<name>.partial-<pid>` and renamed onto `--out`
only when everything is written, with a marker file (`MARKER`, `"complete": true`) inside. A
folder that holds an earlier run is refused unless `overwrite`, and then replaced as a whole at
that last moment. A run that fails or is interrupted leaves `--out` as it was; its partial folder
(with its log) stays beside it for inspection. Problems are `UserError`s naming the folder.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Iterator

from forestslam.errors import UserError

log = logging.getLogger(__name__)

#: Written last into every finished output folder; consumers may check `"complete": true`.
MARKER = ".forest-slam.json"
#: Files that mark a folder as an output of forest-slam (older runs have no MARKER).
_OWN_FILES = (MARKER, "metrics.json", "run.log", "config.yaml", "match_eval.json")


def is_complete(folder: str | os.PathLike) -> bool:
    """True when `folder` is a finished forest-slam output folder (marker with "complete": true)."""
    try:
        return bool(json.loads((Path(folder) / MARKER).read_text()).get("complete"))
    except (OSError, ValueError, AttributeError):
        return False


def _looks_like_ours(folder: Path) -> bool:
    return any((folder / f).exists() for f in _OWN_FILES)


def check_output_folder(out: str | os.PathLike, overwrite: bool = False, flag: str = "--out") -> Path:
    """Refuse an `out` that cannot become a fresh output folder; returns it as a Path.

    A file is refused; a non-empty folder is refused unless `overwrite`, and with it still refused
    when it does not look like a forest-slam output (nothing of the user's is deleted by mistake)."""
    out = Path(out)
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise UserError(f"{flag} {out}: exists and is not a folder (choose a folder name)")
        try:
            entries = list(out.iterdir())
        except OSError as e:
            raise UserError(f"{flag} {out}: cannot list the folder: {e.strerror or e}") from None
        if entries:
            if not overwrite:
                raise UserError(f"{flag} {out}: the folder holds an earlier run ({len(entries)} entries); give "
                                f"--overwrite to replace it as a whole, or choose another folder")
            if not _looks_like_ours(out):
                raise UserError(f"{flag} {out}: the folder is not empty and is not a forest-slam output folder "
                                f"(no {MARKER}, metrics.json or run.log); refusing to replace it even with "
                                f"--overwrite")
    parent = out.parent
    if parent.exists() and not parent.is_dir():
        raise UserError(f"{flag} {out}: {parent} is not a folder")
    return out


@contextlib.contextmanager
def output_folder(out: str | os.PathLike, overwrite: bool = False, command: str = "run",
                  flag: str = "--out") -> Iterator[Path]:
    """Yield a fresh temporary folder beside `out`; on success it becomes `out` (see module doc).

        with output_folder(args.out, args.overwrite, "run") as tmp:
            ... write everything into tmp ...
    """
    out = check_output_folder(out, overwrite, flag)
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"{flag} {out}: cannot create the folder {parent}: {e.strerror or e}") from None
    tmp = parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
    except OSError as e:
        reason = e.strerror or str(e)
        if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            reason += " (the folder is read-only)"
        raise UserError(f"{flag} {out}: cannot write in {parent.resolve()}: {reason}") from None
    try:
        yield tmp
        marker = {"complete": True, "command": command, "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        (tmp / MARKER).write_text(json.dumps(marker) + "\n")
        _move_into_place(tmp, out, overwrite, flag)
    except BaseException:
        if tmp.exists():
            if any(tmp.iterdir()):
                log.error("%s was not written; the partial outputs are in %s", out, tmp)
            else:
                tmp.rmdir()
        raise


def _move_into_place(tmp: Path, out: Path, overwrite: bool, flag: str) -> None:
    # checked again: another process may have written `out` while this one ran
    check_output_folder(out, overwrite, flag)
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        if old.exists():
            shutil.rmtree(old)
        os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        if old is not None:
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
