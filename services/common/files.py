"""Writing a file so that a crash never leaves half of it: a temp file beside it, then a rename.

Every file that a restart reads back (checkpoints, the aggregator's state, fitted parameters) is
written through ``atomic_path``: readers see the old file or the new one, never a torn one, and two
writers each write their own temp file (the last rename wins). The data is flushed to disk before
the rename, so a power cut right after it does not leave an empty file under the new name either.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: str | Path, mode: int = 0o644) -> Iterator[Path]:
    """A fresh temp path in ``path``'s folder (created if missing) to write to; moved over ``path``
    when the block ends, removed if the block raises. The file gets ``mode``: ``mkstemp`` makes its
    temp file 0600, which would leave a model or a state file unreadable to another user (the
    image's non-root user reading a copied checkpoint)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
