"""Writing outputs safely: output folders checked up front, no file written through a symlink.

* :func:`out_dir_arg` / :func:`out_file_arg` are CLI parsers that refuse an empty path
  and a path of the wrong kind (``/dev/null`` or a regular file for a folder) before any
  work starts.
* :func:`prepare_dir` creates a folder and proves it writable.
* :func:`write_text` and :func:`save_figure` write a sibling temporary file and rename it
  over the target: a symlink placed at the target is replaced, its target never touched.
* :func:`open_append` opens a file for appending without following a symlink, and only
  a regular file.
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path
from typing import IO, Any

import typer

from controlagent.errors import ControlAgentError


class OutputError(ControlAgentError):
    """An output path cannot be used (not a directory, not writable, a symlink...)."""


def out_dir_arg(value: str | os.PathLike[str]) -> Path:
    """CLI parser for an output folder: refuses an empty path (which would mean ``.``).

    Everything else is checked by :func:`prepare_dir` when the command starts.
    """
    text = os.fspath(value)
    if not text.strip():
        raise typer.BadParameter("an empty path is not an output directory")
    return Path(text).expanduser()


def out_file_arg(value: str | os.PathLike[str]) -> Path:
    """CLI parser for an output file: refuses an empty path; see :func:`check_out_file`."""
    text = os.fspath(value)
    if not text.strip():
        raise typer.BadParameter("an empty path is not an output file")
    return Path(text).expanduser()


def check_out_file(path: str | os.PathLike[str]) -> Path:
    """Refuse an output file that is a directory, a device, a pipe or in a missing folder."""
    target = Path(path)
    if target.is_symlink():
        return target  # replaced by write_text, never followed
    if target.is_dir():
        raise OutputError(f"{target} is a directory, not a file")
    if target.exists() and not target.is_file():
        raise OutputError(f"{target} is not a regular file")
    if not target.parent.is_dir():
        raise OutputError(f"{target.parent} is not a directory")
    return target


def check_folder(path: str | os.PathLike[str], what: str = "output folder") -> Path:
    """Refuse a folder path that exists as something else or is a dangling symbolic link
    (whose ``mkdir`` would only say "File exists"); a missing folder is fine (created later)."""
    out = Path(path)
    for p in (out, *out.parents):
        if p.is_symlink() and not p.exists():
            raise OutputError(f"{what} {out}: {p} is a symbolic link to {os.readlink(p)}, which does not exist")
        if p.exists():
            if not p.is_dir():
                raise OutputError(f"{what} {out}: {p} exists and is not a folder")
            break
    return out


def prepare_dir(path: str | os.PathLike[str], what: str = "output directory") -> Path:
    """Create ``path`` (with parents) and check that files can be created in it."""
    out = Path(path)
    if str(path) == "":
        raise OutputError(f"an empty path is not an {what}")
    check_folder(out, what)  # a dangling link is named, not met with "File exists"
    if out.exists() and not out.is_dir():
        raise OutputError(f"{what} {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out, prefix=".write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{what} {out} is not writable: {exc.strerror or exc}") from None
    return out


def remove_if_empty(path: str | os.PathLike[str]) -> None:
    """Remove the folder ``path`` when nothing was written into it (a command that failed early)."""
    try:
        Path(path).rmdir()  # refuses a folder that holds anything
    except OSError:
        pass


def _temporary(path: Path) -> tuple[int, Path]:
    """A new temporary file beside ``path`` (created exclusively, never through a link)."""
    check_out_file(path)
    try:
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
    return fd, Path(name)


def _commit(tmp: Path, path: Path) -> None:
    try:
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` to ``path`` atomically; a symlink at ``path`` is replaced, not followed."""
    target = Path(path)
    fd, tmp = _temporary(target)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _commit(tmp, target)
    return target


def save_figure(fig: Any, path: str | os.PathLike[str], **kwargs: Any) -> Path:
    """``fig.savefig`` into ``path`` the same way as :func:`write_text` (PNG unless told)."""
    target = Path(path)
    fd, tmp = _temporary(target)
    try:
        with os.fdopen(fd, "wb") as fh:
            fig.savefig(fh, format=kwargs.pop("format", "png"), **kwargs)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _commit(tmp, target)
    return target


def open_fd(path: str | os.PathLike[str], flags: int, what: str = "file") -> int:
    """``os.open`` that refuses a symlink and anything but a regular file."""
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        if Path(path).is_symlink():
            raise OutputError(f"{path} is a symlink; refusing to write through it") from None
        raise OutputError(f"cannot open {what} {path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise OutputError(f"{path} is not a regular file")
    os.set_blocking(fd, True)
    return fd


def open_append(path: str | os.PathLike[str]) -> IO[str]:
    """A text file opened for appending (created if absent), never through a symlink."""
    fd = open_fd(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    return os.fdopen(fd, "a", encoding="utf-8")
