"""The generated blocks of docs/results.md (bench/results.py): Table 1, the closed-loop models,
the machine, the wall times, and the page's markers, filled in place."""

from __future__ import annotations

import json
import os
import platform
import re
from pathlib import Path
from typing import Any

from training.table import interval_rows


def hms(seconds: float) -> str:
    s = round(seconds)
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h} h {m:02d} min" if h else f"{m} min {s:02d} s" if m else f"{s} s"


def read_json(path: Path) -> Any:
    return json.loads(path.read_text("utf-8"))


def _mae(entry: dict[str, Any] | None) -> str:
    if not entry:
        return "-"
    se = entry.get("mae_ml_se")
    return f"{entry['mae_ml_mean']:.2f}" + ("" if se is None else f" ± {se:.2f}")


TABLE1_COLUMNS = (
    ("vision", "vision"),
    ("tactile", "tactile (tared)"),
    ("fused", "fused (tared)"),
    ("tactile-raw", "tactile (raw)"),
)
ROWS = ("classification", "regression", "multi-task")


def table1_block(metrics: dict[str, Any], fc27: dict[str, Any] | None) -> list[str]:
    """Table 1 (learned cells, the FC 27 column), the references and the intervals, from the
    runs' metrics.json."""
    heads = [h for _, h in TABLE1_COLUMNS] + (["tactile, FC 27 (raw)"] if fc27 else [])
    caption = (
        f"Mean absolute volume error (ml), mean ± standard error over {metrics['folds']} "
        f"{metrics['split']} folds, preset `{metrics['preset']}`"
        + (f" (the FC 27 column: preset `{fc27['preset']}`)" if fc27 else "")
        + "."
    )
    lines = [
        caption,
        "",
        "| task \\ input | " + " | ".join(heads) + " |",
        "|---|" + "---:|" * len(heads),
    ]
    for row in ROWS:
        cells = [_mae(metrics["rows"].get(row, {}).get(key)) for key, _ in TABLE1_COLUMNS]
        if fc27:
            cells.append(_mae(fc27["rows"].get(row, {}).get("tactile")))
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    refs = metrics.get("references") or {}
    if refs:
        lines += [
            "",
            "Closed-form reference estimators on the same folds and held-out frames (penalty "
            "chosen inside each training fold):",
            "",
            "| reference | input | MAE (ml) |",
            "|---|---|---:|",
        ]
        for kind, by_mode in refs.items():
            for mode, entry in by_mode.items():
                lines.append(f"| {kind} | {_reference_input(mode, entry)} | {_mae(entry)} |")
    lines += interval_lines(metrics)
    return lines


def _reference_input(mode: str, entry: dict[str, Any]) -> str:
    """A reference row's input: the image grid, or the tactile input (and the grip force)."""
    if mode == "image":
        return "image (small RGB grid)"
    grip = " + grip force" if "grip_force_n" in (entry.get("features") or []) else ""
    return f"tactile, {mode}{grip}"


def table1_fills_block(
    fills: dict[str, Any], static: dict[str, Any], manifest: dict[str, Any]
) -> list[str]:
    """Table 1 with the fills trained on in every fold (``vt-train --train-also``), beside the
    static-only cells of the same folds; its references and intervals."""
    n_pairs = sum(int(t.get("n_pairs", 0)) for t in manifest["trials"])
    lines = [
        f"The same folds, every fold also trained on the closed-loop recordings' "
        f"{len(manifest['trials'])} open-loop fill trials ({n_pairs} pairs, never held out); "
        f"the held-out trials are the same static ones. Mean absolute volume error (ml), mean "
        f"± standard error over {fills['folds']} {fills['split']} folds, preset "
        f"`{fills['preset']}`; beside each cell, the static-only cell of the table above.",
        "",
        "| task \\ input | vision, + fills | vision, static only | tactile (tared), + fills | "
        "tactile (tared), static only | fused (tared), + fills | fused (tared), static only |",
        "|---|" + "---:|" * 6,
    ]
    for row in ROWS:
        cells = [
            _mae(m["rows"].get(row, {}).get(key))
            for key in ("vision", "tactile", "fused")
            for m in (fills, static)
        ]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    refs, before = fills.get("references") or {}, static.get("references") or {}
    if refs:
        lines += [
            "",
            "The reference estimators, trained with the fills too:",
            "",
            "| reference | input | MAE (ml), + fills | static only |",
            "|---|---|---:|---:|",
        ]
        for kind, by_mode in refs.items():
            for mode, entry in by_mode.items():
                old = (before.get(kind) or {}).get(mode)
                label = _reference_input(mode, entry)
                lines.append(f"| {kind} | {label} | {_mae(entry)} | {_mae(old)} |")
    return lines + _interval_pairs(fills, static)


def _interval_pairs(fills: dict[str, Any], static: dict[str, Any]) -> list[str]:
    """The fills run's intervals beside the static-only run's, model by model."""
    intervals, before = fills.get("intervals") or {}, static.get("intervals") or {}
    if not intervals:
        return []

    def cells(check: dict[str, Any] | None) -> list[str]:
        if not check:
            return ["-", "-"]
        width, mean = check.get("half_width_ml"), check.get("coverage_mean")
        return [
            "-" if width is None else f"{width:.2f}",
            "-" if mean is None else f"{mean:.2f}",
        ]

    lines = [
        "",
        f"Split-conformal intervals at level {fills.get('interval_level'):g}, as above, of the "
        "models trained with the fills and of the static-only ones:",
        "",
        "| model | half-width (ml), + fills | coverage, mean, + fills | half-width (ml), static "
        "only | coverage, mean, static only |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, check in intervals.items():
        lines.append(f"| {name} | " + " | ".join(cells(check) + cells(before.get(name))) + " |")
    return lines


def interval_lines(metrics: dict[str, Any]) -> list[str]:
    intervals = metrics.get("intervals") or {}
    if not intervals:
        return []
    level = metrics.get("interval_level")
    return [
        "",
        f"Split-conformal intervals at level {level:g}: half-width from every fold's held-out "
        "errors; coverage of each fold by the half-width of the other folds (new trials).",
        "",
        *interval_rows(intervals),
    ]


def closed_loop_block(runs: list[dict[str, Any]], manifest: dict[str, Any]) -> list[str]:
    """The closed-loop models' cross-validation on static + fill trials."""
    lines = [
        f"Closed-loop models: {len(manifest['trials'])} trials ({manifest['n_pairs']} pairs, "
        "static and open-loop fills), multi-task, mean absolute error (ml) ± standard error over "
        f"{runs[0]['folds']} grouped folds, and the interval each all-data checkpoint carries.",
        "",
        "| model | tactile input | MAE (ml) | interval half-width (ml) | coverage, mean |",
        "|---|---|---:|---:|---:|",
    ]
    shown: set[str] = set()
    for m in runs:
        for key, entry in m["rows"].get("multi-task", {}).items():
            name = entry["variant"]
            if name in shown:  # a fused run also holds the parts it is made of
                continue
            shown.add(name)
            check = (m.get("intervals") or {}).get(name) or {}
            width, cover = check.get("half_width_ml"), check.get("coverage_mean")
            if key == "vision":
                mode = "none (image only)"
            else:
                mode = "raw" if key.endswith("-raw") else m["tactile_inputs"][0]
            lines.append(
                f"| {name} | {mode} | {_mae(entry)} | "
                f"{'-' if width is None else f'{width:.2f}'} | "
                f"{'-' if cover is None else f'{cover:.2f}'} |"
            )
    return lines


def machine() -> list[str]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f", {kb / 2**20:.0f} GiB memory"
    except (OSError, ValueError, IndexError):
        pass
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return [
        f"{os.cpu_count()} cores ({cpu}){mem}, {gpu}; {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}, torch {torch.__version__}"
    ]


def times_block(
    times: dict[str, Any],
    expected: dict[str, float],
    loads: list[str],
    commits: dict[str, str | None] | None = None,
) -> list[str]:
    """The wall-time table; ``commits``: the code each stage's output was made with (its stamp's
    commit; None: made before stamps recorded it)."""
    commits = commits or {}
    lines = [
        "| stage | wall time | invocations | wall time estimated beforehand | code (commit) |",
        "|---|---:|---:|---:|---|",
    ]
    total = 0.0
    for name, est in expected.items():
        t = times.get(name)
        code = commits.get(name) or "not recorded"
        if t is None:
            lines.append(f"| {name} | - | - | {hms(est)} | - |")
            continue
        total += t["seconds"]
        lines.append(f"| {name} | {hms(t['seconds'])} | {t['invocations']} | {hms(est)} | {code} |")
    lines.append(f"| **all** | **{hms(total)}** | | {hms(sum(expected.values()))} | |")
    lines += ["", *loads]
    return lines


MARKER = re.compile(r"<!-- (?P<name>[a-z0-9-]+) -->\n(?P<body>.*?)<!-- /(?P=name) -->", re.S)


def fill_page(text: str, generated: dict[str, str]) -> str:
    """Replace the body of every ``<!-- NAME -->`` ... ``<!-- /NAME -->`` block of ``text``
    with ``generated[NAME]``; everything else is kept. Every generated block must have its
    markers in the page (none is dropped silently), once: a block whose markers stand twice
    would put its tables on the page twice."""
    names = [m.group("name") for m in MARKER.finditer(text)]
    twice = sorted({n for n in names if names.count(n) > 1 and n in generated})
    if twice:
        raise SystemExit(
            "[results] the page holds the markers of "
            + ", ".join(f"<!-- {n} -->" for n in twice)
            + " more than once; keep one block of each"
        )
    found = set(names)
    missing = sorted(set(generated) - found)
    if missing:
        raise SystemExit(
            "[results] the page lacks the markers of "
            + ", ".join(f"<!-- {n} --> ... <!-- /{n} -->" for n in missing)
        )

    def sub(m: re.Match[str]) -> str:
        name = m.group("name")
        if name not in generated:
            return m.group(0)
        return f"<!-- {name} -->\n{generated[name].rstrip()}\n<!-- /{name} -->"

    return MARKER.sub(sub, text)
