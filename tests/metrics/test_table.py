"""MetricTable: mean ± 1.96·std/√n, n/a cells, markdown / text / JSON."""
from __future__ import annotations

import json
import math

import pytest

from diffkfc.metrics import MetricTable, mean_ci


def test_mean_ci_matches_t2m_statistics():
    m, ci, n = mean_ci([1.0, 2.0, 3.0])
    assert (m, n) == (2.0, 3)
    assert ci == pytest.approx(1.96 * math.sqrt(2 / 3) / math.sqrt(3))  # std with ddof = 0
    assert mean_ci([float("nan"), None, 4.0])[:1] == (4.0,)
    assert math.isnan(mean_ci([5.0])[1])


def test_table_rows_and_formats():
    t = MetricTable(["fid", "rp3", "ade", "ks"], title="Table 2")
    for v in (1.0, 2.0, 3.0):
        t.add("DiffKFC", {"fid": v, "rp3": None, "ade": 0.2, "ks": 0.1})
    t.add("Real", {"ks": 0.125})
    t.note("units: metres")
    assert t.methods == ["DiffKFC", "Real"]
    assert t.cell("DiffKFC", "fid") == "2.000±.924"
    assert t.cell("DiffKFC", "ade") == "0.200±.000"
    assert t.cell("DiffKFC", "rp3") == "n/a"
    assert t.cell("Real", "ks") == "0.125"  # one run: no interval
    assert t.cell("Real", "fid") == "n/a"
    md = t.to_markdown()
    assert "| Method | FID ↓ | R-P Top-3 ↑ | ADE ↓ | KS → |" in md
    assert "| DiffKFC | 2.000±.924 | n/a | 0.200±.000 | 0.100±.000 |" in md
    assert "- units: metres" in md
    txt = t.to_text()
    assert txt.splitlines()[0] == "Table 2" and "2.000±.924" in txt
    data = json.loads(t.to_json())
    assert data["summary"]["DiffKFC"]["fid"]["mean"] == 2.0
    assert data["runs"]["DiffKFC"][0]["rp3"] is None


def test_table_rejects_bad_input():
    with pytest.raises(ValueError, match="columns"):
        MetricTable([])
    t = MetricTable()
    with pytest.raises(ValueError, match="method"):
        t.add("", {"fid": 1.0})
    with pytest.raises(ValueError, match="metrics"):
        t.add("x", [1.0])
