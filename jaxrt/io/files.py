"""Output files: checked before any work starts, written whole or not at all.

Every file jaxrt writes goes through a temporary file in its own folder and a rename, so a reader
never sees half a file. A render's outputs (EXR, PNG preview, manifest) are written as one group:
all temporary files first, and only when every one is complete are they renamed into place, so a
failure (a full disk, a folder made read-only meanwhile) leaves either all of them or none.
"""

from __future__ import annotations

import os
import tempfile
from typing import Callable, Iterable

from jaxrt.errors import JaxrtError

Writer = Callable[[str], object]  # writes the file's content to the path it is given


def check_output_path(path: str, what: str) -> None:
    """Refuse, before any work, an output that could not be written: a path that is a folder, a
    folder that does not exist, one where no file can be created (read-only, /proc, no space for
    even an empty file). `what` names the flag or setting in the message."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise JaxrtError(f"{what}: {path} is a folder; expected a file path")
    if not os.path.isdir(folder):
        raise JaxrtError(f"{what}: the folder {folder} does not exist")
    try:
        fd, probe = tempfile.mkstemp(prefix=".tmp-probe-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise JaxrtError(f"{what}: cannot write in {folder} ({e.strerror or e})") from None


def _temporary_beside(path: str) -> str:
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise JaxrtError(f"{path}: the output folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=folder)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file ordinary permissions
    return tmp


def write_together(files: Iterable[tuple[str, Writer]]) -> None:
    """Write every (path, writer) to a temporary file beside it, then rename them all into place.
    If any write fails, every temporary file is removed and nothing is renamed: a JaxrtError names
    the file and the reason (a KeyboardInterrupt propagates as it is, after the same clean-up)."""
    files = [(os.fspath(path), write) for path, write in files]
    temporaries = []
    try:
        for path, write in files:
            temporaries.append(_temporary_beside(path))
            try:
                write(temporaries[-1])
            except (OSError, RuntimeError) as e:  # (OpenEXR reports a failed write as a RuntimeError)
                others = ", ".join(p for p, _ in files if p != path)
                reason = getattr(e, "strerror", None) or e
                raise JaxrtError(f"cannot write {path} ({reason}); nothing written"
                                 + (f" (nor {others})" if others else "")) from None
        for (path, _), tmp in zip(files, temporaries):
            os.replace(tmp, path)
    finally:
        for tmp in temporaries:
            if os.path.exists(tmp):
                os.unlink(tmp)


def text_writer(text: str) -> Writer:
    """A writer of `text` (UTF-8) for `write_together` / `atomic_write`."""
    def write(path):
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)

    return write


def atomic_write(path: str, write: Writer) -> None:
    """One file through a temporary file in the same folder and a rename."""
    write_together([(path, write)])
