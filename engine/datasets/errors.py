"""The one exception every dataset reader raises for malformed input."""
from __future__ import annotations

import os
from pathlib import Path


class DatasetError(ValueError):
    """Malformed or unreadable dataset input.

    `.path` is the file or folder at fault, `.frame` the frame number (as on disk) or None when
    the problem is not specific to one frame; the message names both.
    """

    def __init__(self, path: str | os.PathLike, frame: int | None, reason: str):
        self.path = Path(path)
        self.frame = None if frame is None else int(frame)
        self.reason = reason
        where = f"{self.path}" if self.frame is None else f"{self.path} (frame {self.frame})"
        super().__init__(f"{where}: {reason}")

    def __reduce__(self):  # keep it picklable across worker processes despite the 3-argument init
        return type(self), (self.path, self.frame, self.reason)
