"""The rendering of bench/table2.py and bench/results.py on synthetic summaries (no fills run)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"


def _load(name: str) -> ModuleType:
    key = f"vt_bench_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, BENCH / f"{name}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        spec.loader.exec_module(module)
    return sys.modules[key]


results = _load("results")
results_page = _load("results_page")
table2 = _load("table2_tables")


def _run(target: float, final: float | None, stop: float | None, truth: float | None, **kw: Any):
    return {
        "log": "fill.mcap",
        "status": "complete",
        "target_ml": target,
        "final_ml": final,
        "stop_estimate_ml": stop,
        "stop_ground_truth_ml": truth,
        "fill_stop": "controller" if stop is not None else "volume_limit",
        "truth_in_interval_at_stop": None,
        "slips": 0,
        "deformations": 0,
        "grasp_controller": True,
        **kw,
    }


def _fill_cell(runs: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "kind": "fill",
        "variant": "tactile-multi",
        "stop_rule": "estimate",
        "filter": False,
        "flow_ml_s": 5.0,
        "target_ml": 80.0,
        "runs": len(runs),
        "camera": False,
        "summary": {"runs_detail": runs},
    }


def test_e_is_target_against_final_volume_not_the_estimate() -> None:
    runs = [
        # the estimate said 84 at the stop (truth 85), the cup ended at 90: E = |80 - 90| = 10
        _run(80.0, 90.0, 84.0, 85.0),
        # E = |80 - 74| = 6; the estimate's error at the stop |78 - 76| = 2
        _run(80.0, 74.0, 78.0, 76.0),
        # never stopped by the controller: the safety limit, E = 70, no estimate error
        _run(80.0, 150.0, None, None),
    ]
    s = table2.fill_stats(runs)
    assert s["error_ml"]["mean"] == pytest.approx((10 + 6 + 70) / 3)
    assert s["error_ml"]["n"] == 3
    assert s["estimate_error_at_stop_ml"]["mean"] == pytest.approx(1.5)
    assert s["estimate_error_at_stop_ml"]["n"] == 2
    assert s["final_minus_target_ml"]["mean"] == pytest.approx((10 - 6 + 70) / 3)
    assert s["ended_by"] == {"controller": 2, "volume_limit": 1}

    row = table2.fill_table([_fill_cell(runs)])[2]
    assert "**28.7 ± 35.9**" in row  # mean and sd of 10, 6, 70
    assert "1.5 ± 0.7 (n=2)" in row
    assert row.endswith("| 2 / 1 / 0 |")
    (line,) = table2.endings_lines([_fill_cell(runs)])
    assert "1 of 3 fills (33.3 %) ended at the safety limit (168 ml commanded;" in line
    assert "commanded; 0 of them with the cup still below Ve, 1 with the cup at or past Ve" in line


def test_a_fill_the_limit_ended_below_its_target_is_told_apart() -> None:
    # the pump delivered less than commanded: the limit came with 76 ml in the cup for Ve 80
    runs = [
        _run(80.0, 81.0, 80.2, 80.1),
        _run(80.0, 76.0, None, None),
        _run(80.0, 83.0, None, None),
    ]
    s = table2.fill_stats(runs)
    assert s["ended_by"] == {"controller": 1, "volume_limit": 2}
    assert s["limit_below_target"] == 1
    assert table2.fill_table([_fill_cell(runs)])[2].endswith("| 1 / 2 (1 below Ve) / 0 |")
    (line,) = table2.endings_lines([_fill_cell(runs)])
    assert (
        "2 of 3 fills (66.7 %) ended at the safety limit (168 ml commanded; 1 of them with the cup "
        in line
    )
    assert "1 with the cup at or past Ve: an estimate that read low" in line
    # under the interval rule a fill stops late by design: its reason is the interval, not a bias
    (line,) = table2.endings_lines([{**_fill_cell(runs), "stop_rule": "interval"}])
    assert "1 with the cup at or past Ve: the interval's lower end still below Ve" in line


def test_wilson_and_newcombe_on_known_values() -> None:
    # Newcombe (1998), Stat. Med. 17: 81/263 -> 0.2553-0.3662; 56/70 - 48/80 -> 0.0524-0.3339
    assert table2.wilson(81, 263) == pytest.approx((0.2553, 0.3662), abs=5e-5)
    assert table2.wilson(8, 10) == pytest.approx((0.4902, 0.9433), abs=5e-5)
    lo, hi = table2.wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=5e-5)
    assert table2.wilson(10, 10)[1] == pytest.approx(1.0)
    assert table2.newcombe(56, 70, 48, 80) == pytest.approx((0.0524, 0.3339), abs=5e-5)


def test_grasp_table_gives_rates_intervals_difference_and_grip() -> None:
    def arm(n_ok: int, n: int, grasp: bool, grip: float) -> list[dict[str, Any]]:
        return [
            _run(
                40.0,
                40.0,
                40.0,
                40.0,
                grasp_controller=grasp,
                grip_below_n=grip,
                slips=int(i >= n_ok),
            )
            for i in range(n)
        ]

    cells = [
        {
            "kind": "grasp",
            "variant": "tactile-multi",
            "target_ml": t,
            "grip_force_n": 0.8,
            "flow_ml_s": 5.0,
            "runs": 10,
            "camera": False,
            "summary": {"runs_detail": arm(9, 10, True, 0.48) + arm(6, 10, False, 0.8)},
        }
        for t in (40.0, 140.0)
    ]
    lines = table2.grasp_table(cells)
    assert len(lines) == 2 + 2 + 1  # header, one row per target, the pooled row
    assert "90 % (9/10; 60-98 %)" in lines[2]
    assert "60 % (6/10; 31-83 %)" in lines[2]
    assert "+30 pt" in lines[2]
    assert "1 / 4" in lines[2]  # runs with a slip
    assert "0.48 / 0.80 (saved 0.32)" in lines[2]
    assert "90 % (18/20;" in lines[-1] and "**all**" in lines[-1]


def test_the_page_keeps_its_prose_and_refuses_missing_markers() -> None:
    page = "# Title\n\nprose 1\n\n<!-- table1 -->\nold\n<!-- /table1 -->\n\nprose 2\n"
    out = results.fill_page(page, {"table1": "| a |\n|---|"})
    assert (
        out == "# Title\n\nprose 1\n\n<!-- table1 -->\n| a |\n|---|\n<!-- /table1 -->\n\nprose 2\n"
    )
    assert results.fill_page(out, {"table1": "| a |\n|---|"}) == out
    with pytest.raises(SystemExit, match="table2"):
        results.fill_page(page, {"table1": "x", "table2": "y"})
    doc = results.DOC.read_text("utf-8")
    names = {m.group("name") for m in results_page.MARKER.finditer(doc)}
    assert {"setup", "commands", "table1", "table2", "grasp", "times"} <= names


def _tables(text: str) -> list[str]:
    """Every Markdown table of ``text``: its header row, rule and rows, as one string."""
    tables, current = [], []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            current.append(line)
        elif current:
            tables.append("\n".join(current))
            current = []
    return tables


def test_no_table_stands_twice_on_the_page_or_in_a_filled_one() -> None:
    doc = results.DOC.read_text("utf-8")
    tables = _tables(doc)
    assert tables and len(tables) == len(set(tables))
    heads = [t.splitlines()[0] for t in tables]
    assert len(heads) == len(set(heads)), "a table's header row stands twice"
    page = "<!-- grasp -->\nold\n<!-- /grasp -->\n\n<!-- grasp -->\nold\n<!-- /grasp -->\n"
    with pytest.raises(SystemExit, match="more than once"):
        results.fill_page(page, {"grasp": "| a |\n|---|"})
    record = {"settings": {"hold_s": 1.0, "seed": 0}, "cells": []}
    assert table2.render_fills(record) == [] and table2.render_grasp(record) == []


def test_table1_block_has_each_column_once_and_the_fc27_column() -> None:
    entry = {"variant": "x", "mae_ml_mean": 10.0, "mae_ml_se": 1.0, "folds": 3}
    metrics = {
        "folds": 3,
        "split": "grouped",
        "preset": "cpu",
        "rows": {"multi-task": {"tactile": entry, "tactile-raw": {**entry, "mae_ml_mean": 12.0}}},
        "references": {"ridge": {"tared": {**entry, "features": ["grip_force_n"]}}},
        "intervals": {"tactile-multi": None},
        "interval_level": 0.9,
    }
    fc27 = {"preset": "cpu-fc27", "rows": {"multi-task": {"tactile": {**entry, "mae_ml_se": None}}}}
    lines = results.table1_block(metrics, fc27)
    head = next(line for line in lines if line.startswith("| task"))
    assert head.count("tactile (raw)") == 1 and "tactile, FC 27 (raw)" in head
    multi = next(line for line in lines if line.startswith("| multi-task"))
    assert multi == "| multi-task | - | 10.00 ± 1.00 | - | 12.00 ± 1.00 | 10.00 |"
    assert "| ridge | tactile, tared + grip force | 10.00 ± 1.00 |" in lines
    assert sum(line.startswith("| task") for line in lines) == 1


def test_the_lead_rows_and_the_simulated_pump_chains_dead_time() -> None:
    from dataclasses import replace

    from rigs.sim.config import SimConfig

    plan = _load("table2_plan")
    cells = plan.plan_cells(
        ["tactile-multi", "fused-multi"], lead=["fused-multi"], grasp_variant=None
    )
    rules = {(c.variant, c.stop_rule) for c in cells}
    assert rules == {
        ("tactile-multi", "estimate"),
        ("fused-multi", "estimate"),
        ("fused-multi", "lead"),
    }
    assert sum(c.stop_rule == "lead" for c in cells) == 16
    cfg = SimConfig()
    lead = plan.sim_stop_lead_s(cfg)
    assert 0.30 < lead < 0.40  # 0.05 off latency + 0.10 spin-down + ~0.15 fall + 0.05
    # each stated parameter counts once: a slower relay adds exactly its latency
    slower = replace(cfg, pump=replace(cfg.pump, off_latency_s=cfg.pump.off_latency_s + 0.2))
    assert plan.sim_stop_lead_s(slower) == pytest.approx(lead + 0.2)


def test_the_confirm_rows_and_their_pump_laws() -> None:
    plan = _load("table2_plan")
    cells = plan.plan_cells(
        ["tactile-multi", "fused-multi"],
        lead=["fused-multi"],
        confirm=["tactile-multi", "fused-multi"],
        grasp_variant=None,
    )
    rules = {(c.variant, c.stop_rule) for c in cells}
    assert ("tactile-multi", "confirm") in rules and ("fused-multi", "confirm-lead") in rules
    assert ("tactile-multi", "confirm-lead") not in rules  # it has no lead rows
    lead = plan.sim_stop_lead_s()
    assert plan.stop_law("estimate") == {
        "stop_rule": "estimate",
        "stop_lead_s": 0.0,
        "stop_confirm": 1,
    }
    assert plan.stop_law("interval")["stop_rule"] == "interval"
    assert plan.stop_law("lead") == {
        "stop_rule": "estimate",
        "stop_lead_s": lead,
        "stop_confirm": 1,
    }
    assert plan.stop_law("confirm")["stop_confirm"] == plan.CONFIRM_STEPS == 2
    assert plan.stop_law("confirm-lead") == {
        "stop_rule": "estimate",
        "stop_lead_s": lead,
        "stop_confirm": 2,
    }


def test_a_partial_run_names_the_cells_it_did_not_run() -> None:
    runs = [_run(80.0, 81.0, 80.2, 79.5) for _ in range(3)]
    record = {
        "settings": {"hold_s": 1.0, "seed": 0},
        "cells": [_fill_cell(runs)],
        "missing": ["fused-multi-lead-flow15-filter0-40", "grasp-tactile-multi-default-40"],
    }
    text = "\n".join(table2.render_fills(record))
    assert "1 planned cell, `fused-multi-lead-flow15-filter0-40`." in text
    assert "grasp-" not in text


def test_a_variant_in_two_runs_is_taken_from_the_run_named_for_it(tmp_path: Path) -> None:
    from schemas.errors import VtError

    find = _load("table2")._find_models
    for run in ("tactile", "fused"):
        for variant in ("tactile-multi", *(["fused-multi"] if run == "fused" else [])):
            (tmp_path / run / variant).mkdir(parents=True)
            (tmp_path / run / variant / "model.ckpt").write_bytes(b"")
    tactile, fused = str(tmp_path / "tactile"), str(tmp_path / "fused")
    with pytest.raises(VtError, match="several runs"):
        find([tactile, fused], ["tactile-multi", "fused-multi"])
    models = find([f"tactile-multi={tactile}", fused], ["tactile-multi", "fused-multi"])
    assert models == {
        "tactile-multi": tmp_path / "tactile" / "tactile-multi" / "model.ckpt",
        "fused-multi": tmp_path / "fused" / "fused-multi" / "model.ckpt",
    }
    with pytest.raises(VtError, match=r"no fused-multi/model\.ckpt"):
        find([f"fused-multi={tactile}"], ["fused-multi"])


def test_closed_loop_models_are_listed_once_each_the_image_model_without_tactile_input() -> None:
    def row(variant: str, mae: float) -> dict[str, Any]:
        return {"variant": variant, "folds": 3, "mae_ml_mean": mae, "mae_ml_se": 0.1}

    tactile = {
        "folds": 3,
        "tactile_inputs": ["tared", "raw"],
        "rows": {"multi-task": {"tactile": row("tactile-multi", 2.33),
                                "tactile-raw": row("tactile-multi-raw", 4.86)}},
    }  # fmt: skip
    fused = {
        "folds": 3,
        "tactile_inputs": ["tared"],
        "rows": {"multi-task": {"fused": row("fused-multi", 2.24),
                                "tactile": row("tactile-multi", 2.33),
                                "vision": row("vision-multi", 5.02)}},
    }  # fmt: skip
    lines = results_page.closed_loop_block([tactile, fused], {"trials": [{}] * 4, "n_pairs": 9})
    body = [line for line in lines if line.startswith("| ") and not line.startswith("| model")]
    assert [line.split(" | ")[0] for line in body] == [
        "| tactile-multi",
        "| tactile-multi-raw",
        "| fused-multi",
        "| vision-multi",
    ]
    assert body[1].split(" | ")[1] == "raw" and body[2].split(" | ")[1] == "tared"
    assert body[3].split(" | ")[1] == "none (image only)"


def test_fills_without_the_grasp_controller_say_so_and_are_a_setting_only_when_asked() -> None:
    runs = [_run(80.0, 81.0, 80.2, 79.5) for _ in range(3)]
    plain = {"settings": {"hold_s": 1.0, "seed": 0}, "cells": [_fill_cell(runs)]}
    off = {"settings": {**plain["settings"], "grasp_controller": False}, "cells": plain["cells"]}
    assert "grasp controller is off" not in "\n".join(table2.render_fills(plain))
    assert "grasp controller is off" in "\n".join(table2.render_fills(off))
    t2 = _load("table2")
    given = ["--run", "x", "--out", "y"]
    for extra, expected in (([], None), (["--no-grasp-controller"], False)):
        args = t2._parser().parse_args([*given, *extra])
        assert t2._settings(args, {}).get("grasp_controller", None) is expected


def test_table1_with_fills_stands_beside_the_static_only_cells() -> None:
    def entry(mae: float) -> dict[str, object]:
        return {"variant": "x", "mae_ml_mean": mae, "mae_ml_se": 0.5, "folds": 3}

    def run(vision: float, ref: float) -> dict[str, object]:
        return {
            "folds": 3,
            "split": "grouped",
            "preset": "cpu",
            "rows": {"multi-task": {"vision": entry(vision), "tactile": entry(2.0)}},
            "references": {"poly2-ridge": {"tared": {**entry(ref), "features": ["grip_force_n"]}}},
        }

    manifest = {"trials": [{"n_pairs": 10}, {"n_pairs": 12}]}
    fills, static = run(4.0, 2.1), run(6.0, 2.0)
    check = {"half_width_ml": 8.0, "coverage_mean": 0.9, "coverage_per_fold": [0.9, 0.9]}
    fills.update(interval_level=0.9, intervals={"vision-multi": check})
    static["intervals"] = {"vision-multi": {**check, "half_width_ml": 11.0}}
    lines = results.table1_fills_block(fills, static, manifest)
    assert "| vision-multi | 8.00 | 0.90 | 11.00 | 0.90 |" in lines
    assert "2 open-loop fill trials (22 pairs, never held out)" in lines[0]
    multi = next(line for line in lines if line.startswith("| multi-task"))
    assert multi == "| multi-task | 4.00 ± 0.50 | 6.00 ± 0.50 | 2.00 ± 0.50 | 2.00 ± 0.50 | - | - |"
    assert "| poly2-ridge | tactile, tared + grip force | 2.10 ± 0.50 | 2.00 ± 0.50 |" in lines
