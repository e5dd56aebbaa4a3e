"""Captions for converted mocap: a CSV (``file,caption`` columns, one row per caption) or
a folder of ``<name>.txt`` files (one caption per line; HumanML3D ``caption#tokens#...``
lines keep the caption), else the file name turned into words (stated as such in the
report and ``meta.json``)."""
from __future__ import annotations

import csv
import re
from pathlib import Path

from .errors import MocapError

__all__ = ["CaptionSource", "caption_from_name"]

_FILE_COLS = ("file", "name", "clip", "path")
_TEXT_COLS = ("caption", "text", "description")


def caption_from_name(name: str) -> str:
    """``"01_02_walk-fast"`` -> ``"walk fast"`` (digits-only parts dropped)."""
    words = [w for w in re.split(r"[^A-Za-z0-9]+", Path(name).name) if w and not w.isdigit()]
    text = " ".join(re.sub(r"(?<=[a-z])(?=[A-Z])", " ", w).lower() for w in words)
    return text or Path(name).name


def _keys(rel: str) -> list[str]:
    """Lookup keys of a source file: relative path with and without suffix, and the stem."""
    p = Path(rel)
    return [str(p).lower(), str(p.with_suffix("")).lower(), p.stem.lower()]


class CaptionSource:
    """``captions_for(rel_path) -> (captions, source)`` where source is ``"csv"``,
    ``"texts"`` or ``"file name"``."""

    def __init__(self, path: "str | Path | None" = None):
        self.path = Path(path) if path is not None else None
        self._table: dict[str, list[str]] = {}
        self.kind = "file name"
        if self.path is None:
            return
        if self.path.is_dir():
            self.kind = "texts"
            for f in sorted(self.path.rglob("*.txt")):
                caps = [l.split("#", 1)[0].strip() for l in f.read_text(encoding="utf-8").splitlines()]
                caps = [c for c in caps if c]
                if caps:
                    for k in _keys(str(f.relative_to(self.path))):
                        self._table.setdefault(k, caps)
        elif self.path.is_file():
            self.kind = "csv"
            self._read_csv()
        else:
            raise ValueError(f"--captions {self.path}: not found (expected a CSV file or a texts/ folder)")

    def _read_csv(self) -> None:
        with open(self.path, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = [h.strip().lower() for h in next(reader, [])]
            fcol = next((header.index(c) for c in _FILE_COLS if c in header), None)
            tcol = next((header.index(c) for c in _TEXT_COLS if c in header), None)
            if fcol is None or tcol is None:
                raise MocapError(self.path, f"CSV header needs a file column ({'/'.join(_FILE_COLS)}) and a caption "
                                            f"column ({'/'.join(_TEXT_COLS)}), got {header}", line=1)
            for row in reader:
                if not any(c.strip() for c in row):
                    continue
                if len(row) <= max(fcol, tcol) or not row[tcol].strip():
                    raise MocapError(self.path, f"row has no caption: {row}", line=reader.line_num)
                for k in _keys(row[fcol].strip()):
                    self._table.setdefault(k, []).append(row[tcol].strip())

    def captions_for(self, rel: str) -> tuple[list[str], str]:
        for k in _keys(rel):
            if k in self._table:
                return list(self._table[k]), self.kind
        return [caption_from_name(Path(rel).stem)], "file name"
