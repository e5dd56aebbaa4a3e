"""The one error type of the mocap readers: a ``ValueError`` that names the file and the
line (text formats) or frame (binary arrays) where the input went wrong."""
from __future__ import annotations

from pathlib import Path

__all__ = ["MocapError"]


class MocapError(ValueError):
    """Bad mocap input. ``str(e)`` reads ``FILE:LINE: message`` (or ``FILE (frame K):
    message``); the parts are kept as ``file``, ``line``, ``frame`` and ``reason``."""

    def __init__(self, file: "str | Path", reason: str, *, line: "int | None" = None,
                 frame: "int | None" = None):
        self.file, self.reason, self.line, self.frame = str(file), reason, line, frame
        where = self.file
        if line is not None:
            where += f":{line}"
        if frame is not None:
            where += f" (frame {frame})"
        super().__init__(f"{where}: {reason}")

    def as_dict(self) -> dict:
        """The report entry of ``convert_report.json``."""
        return {"file": self.file, "line": self.line, "frame": self.frame, "error": self.reason}
