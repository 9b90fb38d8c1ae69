"""The result table printed by `make train` / `make eval` (`experiments.evaluate.format_table`):
columns sized to their content, every field in its dataset unit at a readable scale."""

from __future__ import annotations

import re

from experiments.evaluate import format_table

DP_UNITS = {"length": "m", "stress": "Pa", "time": "load step"}  # data_tools.families.UNITS


def row(model, pos, stress, pos_std=None, stress_std=None, dataset="dp-small"):
    """A metrics.json-like row: errors x10³ in dataset units, the same for 50 and ALL."""
    r = {"model": model, "dataset": dataset, "rmse_50": {"pos": pos, "stress": stress},
         "rmse_all": {"pos": 2 * pos, "stress": 2 * stress}}
    if pos_std is not None:
        r["rmse_50_std"] = {"pos": pos_std, "stress": stress_std}
        r["rmse_all_std"] = {"pos": 2 * pos_std, "stress": 2 * stress_std}
    return r


def cells(line):
    """(start, end) offsets of the entries of a table line (entries are apart by 2+ spaces)."""
    return [m.span() for m in re.finditer(r"\S+(?: \S+)*", line)]


def test_wide_dp_stress_keeps_columns_aligned():
    rows = [row("maven", 3.5, 9_366_576.8, 0.59, 7_431_865.0),
            row("const.vel.", 41.0, 52_000_000.0, 9.1, 30_000_000.0),
            row("scripted fit", 12.0, 20_000_000.0)]
    lines = format_table(rows, DP_UNITS).splitlines()
    head, rule, body = lines[1], lines[2], lines[3:]
    assert len(body) == 6 and set(rule) == {"-"} and len(rule) == len(head)
    spans = cells(head)
    assert [head[a:b] for a, b in spans] == ["Model", "Rollout", "Pos [mm]", "Stress [kPa]"]
    for line in body:
        got = cells(line)
        assert len(got) == 4 and len(line) <= len(head)
        assert [a for a, _ in got[:2]] == [a for a, _ in spans[:2]]  # text left-aligned
        assert [b for _, b in got[2:]] == [b for _, b in spans[2:]]  # numbers right-aligned
    # 3.5 x10³ m = 3.5 mm; 9,366,576.8 x10³ Pa = 9,366.6 Pa = 9.37 kPa
    maven_50 = [body[0][a:b] for a, b in cells(body[0])]
    assert maven_50 == ["maven", "50", "3.50 ± 0.59", "9.37 ± 7.43"]
    assert [body[5][a:b] for a, b in cells(body[5])] == ["scripted fit", "ALL", "24.0", "40.0"]


def test_scale_follows_the_unit_and_the_values():
    # mbd: mm and MPa; 0.9 x10³ mm = 900 nm, 1,200 x10³ MPa = 1.2 MPa; peeq (a strain)
    # has no unit: 0.5 x10³ = 500 x10⁻⁶
    r = {"model": "mgn", "dataset": "mbd-small", "rmse_50": {"pos": 0.9, "stress": 1200.0,
                                                            "peeq": 0.25},
         "rmse_all": {"pos": 0.3, "stress": None, "peeq": 0.5}}
    lines = format_table([r], {"length": "mm", "stress": "MPa"}).splitlines()
    entries = [[line[a:b] for a, b in cells(line)] for line in lines[1:2] + lines[3:]]
    assert entries == [["Model", "Rollout", "Pos [nm]", "Stress [MPa]", "Peeq [10^-6]"],
                       ["mgn", "50", "900", "1.20", "250"],
                       ["mgn", "ALL", "300", "n/a", "500"]]
    # a unit without SI prefixes keeps its name, scaled by a power of ten
    lines = format_table([row("gt", 0.5, 0.5, dataset="cavity_grasping")],
                         {"length": "unknown"}).splitlines()
    assert [lines[1][a:b] for a, b in cells(lines[1])][2:] == [
        "Pos [10^-3 unknown]", "Stress [10^-3 unknown]"]
    assert [lines[k][a:b] for k in (3, 4) for a, b in cells(lines[k])[2:]] == [
        "0.500", "0.500", "1.00", "1.00"]  # ALL is twice 50: 1.0 x10⁻³ is on the scale
