"""Table 2-style result tables: method → metrics, mean ± 95 % confidence interval.

Each :meth:`MetricTable.add` records one run (one repeat) of a method; the table shows,
per metric, the mean over runs and, with two or more runs, ``± 1.96 · std / √n`` (``std``
with ``ddof = 0``, as T2M's ``get_metric_statistics`` used for the paper's tables).
Missing metrics (absent, ``None`` or NaN) print as ``n/a``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

__all__ = ["MetricTable", "MetricSpec", "METRICS", "TABLE2_COLUMNS", "mean_ci"]


@dataclass(frozen=True)
class MetricSpec:
    """A column: ``label`` in the header, ``better`` ∈ ``"↓"`` (lower), ``"↑"`` (higher),
    ``"→"`` (closer to real)."""

    key: str
    label: str
    better: str = ""


METRICS: dict[str, MetricSpec] = {s.key: s for s in (
    MetricSpec("fid", "FID", "↓"),
    MetricSpec("rp1", "R-P Top-1", "↑"),
    MetricSpec("rp2", "R-P Top-2", "↑"),
    MetricSpec("rp3", "R-P Top-3", "↑"),
    MetricSpec("mm_dist", "MM-Dist", "↓"),
    MetricSpec("diversity", "Diversity", "→"),
    MetricSpec("multimodality", "MModality", "↑"),
    MetricSpec("div_joints", "Div (joints)", "→"),
    MetricSpec("ade", "ADE", "↓"),
    MetricSpec("kerr", "K-Err", "↓"),
    MetricSpec("kerr_pose", "K-Err (pose)", "↓"),
    MetricSpec("ks", "KS", "→"),
    MetricSpec("skate", "Skate", "↓"),
)}

#: The paper's Table 2 columns.
TABLE2_COLUMNS = ("fid", "rp3", "diversity", "ade", "kerr", "ks")


def mean_ci(values: Iterable[float]) -> tuple[float, float, int]:
    """``(mean, 1.96 · std / √n, n)`` over the finite values (``nan`` mean when none; the
    interval is ``nan`` for fewer than two values)."""
    v = np.asarray([float(x) for x in values if x is not None], dtype=np.float64)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return float("nan"), float("nan"), 0
    ci = float(1.96 * v.std() / math.sqrt(n)) if n >= 2 else float("nan")
    return float(v.mean()), ci, n


def _fmt(x: float, digits: int, short: bool = False) -> str:
    s = f"{x:.{digits}f}"
    if short and abs(x) < 1 and s.startswith(("0.", "-0.")):
        s = s.replace("0.", ".", 1)  # the paper's "±.031"
    return s


class MetricTable:
    """Rows of methods, columns of metrics.

    >>> t = MetricTable(["fid", "ade"])
    >>> t.add("DiffKFC", {"fid": 0.11, "ade": 0.20}); t.add("DiffKFC", {"fid": 0.13, "ade": 0.21})
    >>> print(t.to_markdown())  # doctest: +SKIP
    """

    def __init__(self, columns: Sequence[str] = TABLE2_COLUMNS, *, title: str = "", digits: int = 3) -> None:
        if isinstance(columns, str) or not columns:
            raise ValueError(f"columns must be a non-empty list of metric keys, got {columns!r}")
        self.columns = [str(c) for c in columns]
        self.title = title
        self.digits = int(digits)
        self.notes: list[str] = []
        self._runs: dict[str, list[dict[str, float]]] = {}

    # ------------------------------------------------------------------ data
    def add(self, method: str, metrics: Mapping[str, Any]) -> None:
        """Record one run of ``method`` (keys outside ``columns`` are kept, not shown)."""
        if not isinstance(method, str) or not method:
            raise ValueError(f"method must be a non-empty str, got {method!r}")
        if not isinstance(metrics, Mapping):
            raise ValueError(f"metrics must be a mapping metric -> value, got {type(metrics).__name__}")
        row = {}
        for k, v in metrics.items():
            row[str(k)] = float("nan") if v is None else float(v)
        self._runs.setdefault(method, []).append(row)

    def note(self, text: str) -> None:
        self.notes.append(str(text))

    @property
    def methods(self) -> list[str]:
        return list(self._runs)

    def runs(self, method: str) -> list[dict[str, float]]:
        return [dict(r) for r in self._runs[method]]

    def summary(self) -> dict[str, dict[str, dict[str, float]]]:
        """``{method: {metric: {"mean", "ci", "n"}}}`` over every metric recorded."""
        out: dict[str, dict[str, dict[str, float]]] = {}
        for method, runs in self._runs.items():
            keys = list(dict.fromkeys(k for r in runs for k in r))
            out[method] = {}
            for k in keys:
                m, ci, n = mean_ci(r.get(k) for r in runs)
                out[method][k] = {"mean": m, "ci": ci, "n": n}
        return out

    def cell(self, method: str, key: str) -> str:
        m, ci, n = mean_ci(r.get(key) for r in self._runs[method])
        if n == 0:
            return "n/a"
        s = _fmt(m, self.digits)
        if n >= 2:
            s += "±" + _fmt(ci, self.digits, short=True)
        return s

    # ------------------------------------------------------------------ output
    def header(self) -> list[str]:
        heads = ["Method"]
        for c in self.columns:
            spec = METRICS.get(c, MetricSpec(c, c))
            heads.append(f"{spec.label} {spec.better}".strip())
        return heads

    def rows(self) -> list[list[str]]:
        return [[m] + [self.cell(m, c) for c in self.columns] for m in self._runs]

    def to_markdown(self) -> str:
        head = self.header()
        lines = []
        if self.title:
            lines += [f"**{self.title}**", ""]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|")
        lines += ["| " + " | ".join(r) + " |" for r in self.rows()]
        if self.notes:
            lines.append("")
            lines += [f"- {n}" for n in self.notes]
        return "\n".join(lines) + "\n"

    def to_text(self) -> str:
        head, rows = self.header(), self.rows()
        widths = [max(len(x) for x in col) for col in zip(head, *rows)]

        def line(cells):
            return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

        out = [self.title] if self.title else []
        out += [line(head), "  ".join("-" * w for w in widths)] + [line(r) for r in rows]
        out += [f"* {n}" for n in self.notes]
        return "\n".join(out) + "\n"

    def __str__(self) -> str:
        return self.to_text()

    def to_json(self) -> str:
        """Every run, the summary and the notes, as JSON (NaN → null)."""
        def clean(x):
            if isinstance(x, float) and not math.isfinite(x):
                return None
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, list):
                return [clean(v) for v in x]
            return x

        data = {"title": self.title, "columns": self.columns, "runs": self._runs,
                "summary": self.summary(), "notes": self.notes}
        return json.dumps(clean(data), indent=2, ensure_ascii=False) + "\n"
