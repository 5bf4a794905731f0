"""Writing files atomically: a temporary file beside the target, renamed over it when complete.

A reader (or a resumed run) therefore sees the old file or the new one, never a part of either,
and a failed write (a full disk, a read-only directory) leaves no temporary file behind. A killed
one cannot clean up after itself: its temporary file (named `.TARGET.PID.RANDOM.tmp`) stays until
the next write of the same target, which removes every such file whose writer is no longer alive.
The pid in the name is what tells a dead writer's file from a live one's (another thread of this
process, or another process, writing the same target at the same moment).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: Path, write: Callable[[Path], object], suffix: str = ".tmp") -> None:
    """Call `write(tmp)` for a temporary path beside `path`, then rename it to `path`.

    Args:
        path: The file to create or replace.
        write: Writes the whole content to the path it is given.
        suffix: Ends the temporary file's name (`.tmp.npz` for `np.savez`, which adds `.npz`).

    Raises:
        OSError: The write or the rename failed; torch's `RuntimeError` for a file it could not
            write (it raises that, not `OSError`, for a missing directory or a full disk) is
            turned into one, so callers catch one type.
    """
    _remove_stale(path, suffix)
    # A unique name: two writers of one path (render threads) never share a temporary file.
    try:
        handle, name = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=suffix, dir=path.parent)
    except OSError as error:
        raise _naming(error, path) from error
    os.close(handle)
    tmp = Path(name)
    try:
        write(tmp)
        tmp.replace(path)
    except RuntimeError as error:
        tmp.unlink(missing_ok=True)
        raise OSError(f"could not write {path}: {str(error).strip().splitlines()[0]}") from error
    except OSError as error:
        tmp.unlink(missing_ok=True)
        raise _naming(error, path) from error
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _naming(error: OSError, path: Path) -> OSError:
    """`error` about `path` itself, not the temporary file beside it that the user never named."""
    return OSError(error.errno, error.strerror or str(error), str(path))


def _remove_stale(path: Path, suffix: str) -> None:
    """Remove the temporary files of writes of `path` whose process has died (a kill, a crash)."""
    prefix = f".{path.name}."
    try:
        candidates = [
            p for p in path.parent.iterdir() if p.name.startswith(prefix) and p.name.endswith(suffix)
        ]
    except OSError:  # no directory yet, or not readable: the write itself says so
        return
    for candidate in candidates:
        pid = candidate.name[len(prefix) :].split(".", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            candidate.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    """Whether a process `pid` exists (this one included)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # it exists, but belongs to someone else
        return True
    return True
