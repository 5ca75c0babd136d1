"""benchmarks/copilot_kinds.py's own logic, without flying: the row syntax, merging tables
flown over column groups, the markdown table and the gamma figure (the flights themselves
are the rollout engine's, tested in test_evaluate.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import copilot_kinds as ck  # noqa: E402


def test_row_syntax():
    assert ck.parse_row("none=none") == ("none", "none", {})
    assert ck.parse_row("d=models/x.npz?gamma=0.4") == ("d", "models/x.npz", {"gamma": 0.4})
    assert ck.parse_row("i=x.npz?gamma=0.2&goals=33") == (
        "i",
        "x.npz",
        {"gamma": 0.2, "n_goals": 33},
    )
    for bad in ("noequals", "=x.npz", "d=x.npz?beta=1"):
        with pytest.raises(SystemExit):
            ck.parse_row(bad)


def _cell(success, crash, change=0.0):
    return {
        "success": success,
        "crash": crash,
        "timeout": round(1 - success - crash, 3),
        "mean_residual_norm": change,
    }


def _table(columns, rows, command):
    return {
        "env": "lunar_lander",
        "episodes": 10,
        "seed": 1,
        "columns": {c: {"pilot": c} for c in columns},
        "rows": {
            name: {"source": source, **options, "cells": {c: cells[c] for c in columns}}
            for name, (source, options, cells) in rows.items()
        },
        "seconds": 2.0,
        "machine": {"device_kind": "cpu"},
        "command": command,
    }


E, N = "expert", "noisy 0.5"
CELLS = {
    "none": ("none", {}, {E: _cell(0.9, 0.1), N: _cell(0.2, 0.7)}),
    "d 0.4": ("d.npz", {"gamma": 0.4}, {E: _cell(0.8, 0.1, 0.5), N: _cell(0.7, 0.1, 0.6)}),
    "d 0.2": ("d.npz", {"gamma": 0.2}, {E: _cell(0.9, 0.1, 0.2), N: _cell(0.3, 0.6, 0.2)}),
}


def test_merge_joins_column_groups_in_the_canonical_order(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_table(["noisy 0.5"], CELLS, "first")))
    b.write_text(json.dumps(_table(["expert"], CELLS, "second")))
    merged = ck.merge([str(a), str(b)])
    assert list(merged["columns"]) == ["expert", "noisy 0.5"]  # COLUMNS' order
    assert merged["rows"]["d 0.4"]["cells"]["noisy 0.5"]["success"] == 0.7
    assert merged["rows"]["d 0.4"]["gamma"] == 0.4
    assert [p["command"] for p in merged["parts"]] == ["first", "second"]
    assert merged["seconds"] == 4.0 and "command" not in merged
    # a merged table merges again, keeping its parts
    m = tmp_path / "m.json"
    m.write_text(json.dumps(merged))
    assert [p["command"] for p in ck.merge([str(m)])["parts"]] == ["first", "second"]
    lines = ck.markdown(merged).splitlines()
    assert lines[0] == "| copilot | expert | noisy 0.5 |"
    assert lines[3] == "| d 0.4 | 0.800 / 0.100 / 0.100 | 0.700 / 0.100 / 0.200 |"
    other = _table(["expert"], {"none": CELLS["none"]}, "x")
    c = tmp_path / "c.json"
    c.write_text(json.dumps(other))
    with pytest.raises(SystemExit, match="different rows"):
        ck.merge([str(a), str(c)])


def test_gamma_plot_draws_the_diffusion_rows(tmp_path):
    table = _table(["expert", "noisy 0.5"], CELLS, "t")
    out = tmp_path / "g.png"
    ck.gamma_plot(table, str(out))
    assert out.stat().st_size > 10_000
    with pytest.raises(SystemExit, match="gamma"):
        ck.gamma_plot(_table(["expert"], {"none": CELLS["none"]}, "t"), str(out))
