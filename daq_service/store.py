"""Files that survive a kill at any moment: write a temporary file, fsync, rename over the old one.

The previous good version is kept beside the current one (``NAME.prev``), so a file found corrupt
(a bad disk, a hand edit) is reported and the last good version is used instead.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json(path: Path, obj: Any) -> None:
    """Atomically replace ``path`` with ``obj`` as JSON, keeping the old version as ``path.prev``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=1)
            fh.flush()
            os.fsync(fh.fileno())
        if path.exists():
            os.replace(path, path.with_name(path.name + ".prev"))
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_json(path: Path) -> tuple[Any | None, str]:
    """(content, warning): the current version, or the previous one when the current is missing or
    corrupt (with a warning naming the file), or (None, "") when there is neither."""
    path = Path(path)
    warning = ""
    for candidate in (path, path.with_name(path.name + ".prev")):
        if not candidate.exists():
            continue
        try:
            return json.loads(candidate.read_text(encoding="utf-8")), warning
        except (json.JSONDecodeError, UnicodeDecodeError, OSError) as exc:
            warning = f"{candidate} is corrupt ({exc}); using the last good version"
            log.error(warning)
    return None, warning
