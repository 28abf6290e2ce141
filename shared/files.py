"""Files replaced so that a crash or a power cut leaves the old content or the new, never a mix.

    write_atomic(state_dir / "last_seq.json", data)            # any state or data file
    write_atomic(key_path, pem, mode=0o600)                    # a secret

Every file the agent, the cloud and the simulator keep (spool manifests, the last handled
recommendations, stored captures, signing keys and state, the simulated parameter memory) is
written through :func:`write_atomic`. The capture writer streams into its own ``.part`` and
finishes it the same way: fsync, rename, :func:`fsync_dir`.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path


def write_atomic(path: str | Path, data: bytes, mode: int | None = None) -> None:
    """Replace ``path`` by ``data`` atomically and durably.

    The bytes go to a temporary file in the same folder (so the rename cannot cross file
    systems), which is fsynced, renamed over ``path`` (``os.replace``), and then the folder is
    fsynced so that the rename itself survives a power cut. On any failure (disk full, read-only,
    an interrupt) the temporary file is removed, ``path`` keeps its old content and the error
    propagates.

    Parameters
    ----------
    path : the file to replace; its folder must exist.
    data : the whole new content.
    mode : permission bits of the new file (less the umask), e.g. ``0o600`` for a secret;
        default ``0o666`` less the umask, as :func:`open` creates files.
    """
    path = Path(path)
    # One temporary name per file, so that one a killed process left (SIGKILL, power cut) is
    # removed by the next write instead of piling up; writers of one file in this process take
    # turns, so none removes or renames another's temporary file.
    tmp = path.with_name(path.name + ".tmp")
    with _LOCKS[hash(str(path)) % len(_LOCKS)]:
        tmp.unlink(missing_ok=True)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 if mode is None else mode)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
            raise
    fsync_dir(path.parent)


_LOCKS = tuple(threading.Lock() for _ in range(64))   # striped by path: bounded, rarely shared


def fsync_dir(folder: str | Path) -> None:
    """Make a rename in ``folder`` durable; best effort (some file systems refuse a folder's
    fsync, and the file's own content is already on disk then)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
