"""bench/results.py's stage runner: a stage runs once, a stale one stops the run, and the Table
2 stages run as processes side by side that share one folder (real subprocesses, a small
script standing in for a stage's command)."""

from __future__ import annotations

import fnmatch
import json
import shlex
from pathlib import Path

import pytest

from tests.bench.test_bench_results import _load

results = _load("results")
stages_mod = _load("results_stages")

# Appends its arguments to OUT/calls; with --cells, waits for the other part to start (so the
# parts must run at the same time), and writes OUT/cells/<part>; without, OUT/table.json. "fail" in
# the cells exits 3.
SCRIPT = """
import sys, time
from pathlib import Path
out = Path(sys.argv[1])
out.mkdir(exist_ok=True)
with open(out / "calls", "a") as f:
    f.write(" ".join(sys.argv[2:]) + "\\n")
if "--cells" in sys.argv:
    part = sys.argv[sys.argv.index("--cells") + 1]
    (out / "cells").mkdir(exist_ok=True)
    (out / "settings.json").write_text("{}")
    (out / "cells" / part).write_text("")
    if "fail" in part:
        sys.exit(3)
    if "slow" in part:
        time.sleep(30)
        (out / "cells" / (part + ".done")).write_text("")
        sys.exit(0)
    deadline = time.monotonic() + 20
    while len(list((out / "cells").iterdir())) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    (out / "cells" / (part + ".saw-both")).write_text(
        str(len(list((out / "cells").iterdir())) >= 2))
else:
    (out / "table.json").write_text("{}")
"""


def _argv(tmp_path: Path, out: Path) -> list[str]:
    script = tmp_path / "stage.py"
    script.write_text(SCRIPT, "utf-8")
    return [stages_mod.PYTHON, str(script), str(out)]


def test_parts_run_side_by_side_then_the_whole_command_once(tmp_path: Path) -> None:
    out = tmp_path / "t2"
    st = stages_mod.Stages(tmp_path)
    argv = _argv(tmp_path, out)
    st.run("table2", argv, produces=out / "table.json", parts=[["a", "b"], ["c"]],
           ready=out / "settings.json")  # fmt: skip
    calls = (out / "calls").read_text().splitlines()
    assert sorted(calls[:2]) == ["--cells a,b", "--cells c"] and calls[2] == ""
    assert (out / "cells" / "a,b.saw-both").read_text() == "True"
    assert (out / "cells" / "c.saw-both").read_text() == "True"
    assert st.times["table2"]["invocations"] == 1
    # done: not run again
    st.run("table2", argv, produces=out / "table.json", parts=[["a", "b"], ["c"]])
    assert len((out / "calls").read_text().splitlines()) == 3


def test_a_failing_part_fails_the_stage_and_is_not_stamped(tmp_path: Path) -> None:
    out = tmp_path / "t2"
    st = stages_mod.Stages(tmp_path)
    with pytest.raises(SystemExit, match="exit code 3"):
        st.run("table2", _argv(tmp_path, out), produces=out / "table.json",
               parts=[["slow"], ["fail"]], ready=out / "settings.json")  # fmt: skip
    assert not (tmp_path / ".stage-table2.json").exists()
    assert not (out / "table.json").exists()  # the whole command did not run
    # the other part was interrupted, not waited for
    assert (out / "cells" / "slow").exists() and not (out / "cells" / "slow.done").exists()


def test_a_stage_made_before_its_input_ran_again_stops_the_run(tmp_path: Path) -> None:
    rec, lab = tmp_path / "rec", tmp_path / "lab"
    st = stages_mod.Stages(tmp_path)
    rec_argv, lab_argv = _argv(tmp_path, rec), _argv(tmp_path, lab)
    st.run("record", rec_argv, produces=rec / "table.json")
    st.run("label", lab_argv, produces=lab / "table.json", needs=["record"])
    assert st.done("label", lab_argv, lab / "table.json", ["record"])
    # the recording runs again with another command (more trials, say)
    st.run("record", [*rec_argv, "more"], produces=rec / "table.json")
    with pytest.raises(SystemExit, match=r"lab was made before record ran again; move it away"):
        st.run("label", lab_argv, produces=lab / "table.json", needs=["record"])
    assert (lab / "table.json").exists()  # nothing removed
    # moved away: runs again from the new recording, and its time is its own
    lab.rename(tmp_path / "lab-old")
    st.run("label", lab_argv, produces=lab / "table.json", needs=["record"])
    assert st.times["label"]["invocations"] == 1
    stamp = json.loads((tmp_path / ".stage-label.json").read_text())
    assert (
        stamp["inputs"]["record"]
        == json.loads((tmp_path / ".stage-record.json").read_text())["finished"]
    )


def test_a_training_stage_trained_with_another_preset_stops_the_run(tmp_path: Path) -> None:
    """``--preset cpu`` reads the same after the cpu preset changed: the run's own record says
    what it was trained with."""
    from training.presets import cpu

    out = tmp_path / "train"
    out.mkdir()
    argv = ["vt-train", "data", "--out", str(out), "--preset", "cpu", "--epochs", "3"]
    produces = out / "metrics.json"
    produces.write_text("{}")
    stamp = {"command": shlex.join(argv), "finished": 1.0, "inputs": {}}
    (tmp_path / ".stage-train.json").write_text(json.dumps(stamp))
    st = stages_mod.Stages(tmp_path)

    def trained_with(**changes: object) -> None:
        preset = {**json.loads(json.dumps(cpu().to_dict())), "epochs": 3, **changes}
        for key in [k for k, v in changes.items() if v is None]:
            del preset[key]  # a field the record predates
        (out / "run.json").write_text(json.dumps({"config": {"preset": preset}}))

    trained_with()
    assert st.done("train", argv, produces)
    trained_with(lr=1e-3)
    with pytest.raises(SystemExit, match=r"train was trained with another cpu preset .*\(lr\)"):
        st.done("train", argv, produces)
    trained_with(epochs=8)  # the command's --epochs is part of what it resolves to
    with pytest.raises(SystemExit, match=r"\(epochs\)"):
        st.done("train", argv, produces)
    # a field added since, whose default is what the run did: not a change
    trained_with(crop_pad_px=None)
    assert st.done("train", argv, produces)
    # one whose default is not what the preset now says: the run did the default
    trained_with(fusion=None)
    with pytest.raises(SystemExit, match=r"\(fusion\)"):
        st.done("train", argv, produces)
    assert stages_mod.preset_change(["vt-label", "x", "--out", str(out)]) == []


def test_a_stamp_records_the_code_it_ran_and_the_wall_time_table_shows_it(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    st = stages_mod.Stages(tmp_path)
    st.run("record", _argv(tmp_path, out), produces=out / "table.json")
    commit = st.commit_of("record")
    assert commit is not None and commit == stages_mod.git_commit() and commit != "unknown"
    assert st.commit_of("label") is None  # never run
    page = _load("results_page")
    lines = page.times_block(
        st.times, {"record": 60.0, "label": 30.0}, [], {"record": commit, "label": None}
    )
    assert lines[0].endswith("| code (commit) |")
    assert any(line.startswith("| record |") and line.endswith(f"| {commit} |") for line in lines)
    assert any(line.startswith("| label | - | - |") and line.endswith("| - |") for line in lines)


def test_a_table2_stage_is_estimated_as_its_two_processes_take_it() -> None:
    size = results.SIZES["full"]
    work, wall = results.estimate(size), results.wall_estimate(size)
    for name in results.TABLE2_STAGES:
        assert 0.45 * work[name] < wall[name] < 0.6 * work[name]
    assert all(wall[n] == work[n] for n in work if n not in results.TABLE2_STAGES)


def test_the_table2_cells_split_into_two_disjoint_balanced_parts() -> None:
    size = results.SIZES["full"]
    plan = results.commands(size, stages_mod.Paths(Path("runs/results")))
    for name, (cells, _) in results.table2_plans(plan).items():
        parts = results.split_cells(cells)
        assert len(parts) == 2
        names = [c.name for c in cells]
        # every cell in exactly one part, and each name (a --cells pattern) matches only itself
        assert sorted(n for part in parts for n in part) == sorted(names)
        for part in parts:
            for pattern in part:
                assert [n for n in names if fnmatch.fnmatchcase(n, pattern)] == [pattern]
        cost = {c.name: c.expected_wall_s(1.0) for c in cells}
        loads = [sum(cost[n] for n in part) for part in parts]
        assert abs(loads[0] - loads[1]) <= max(cost.values()), name
    # a plan of one cell: one part
    tiny = results.commands(results.SIZES["tiny"], stages_mod.Paths(Path("runs/results-tiny")))
    one = results.table2_plans(tiny)["table2-nograsp"][0][:1]
    assert results.split_cells(one) == [[one[0].name]]


def test_every_stage_that_reads_another_names_it() -> None:
    size = results.SIZES["full"]
    plan = results.commands(size, stages_mod.Paths(Path("runs/results")))
    names = [n for n, _, _ in plan]
    for name in names:
        for need in results.needs(name, plan):
            assert need in names and names.index(need) < names.index(name)
    assert set(results.needs("label-closed-loop", plan)) >= {
        "record-static",
        "record-fill5-grip2.4",
        "record-fill15-grip6.4",
    }
    assert results.needs("table2-nograsp", plan) == (
        "train-closed-loop-tactile",
        "train-closed-loop-fused",
    )


def test_the_table2_stages_cells_and_folder_are_read_from_their_own_commands() -> None:
    """The split and the second process's start come from each stage's command line, parsed
    and planned by bench/table2.py itself (``plan_of``, what its run plans)."""
    size = results.SIZES["full"]
    p = stages_mod.Paths(Path("/x/results"))
    plans = results.table2_plans(results.commands(size, p))
    assert set(plans) == set(results.TABLE2_STAGES)
    cells, ready = plans["table2"]
    assert ready == p.table2 / "settings.json"
    fills = [c for c in cells if c.kind == "fill"]
    assert {c.flow_ml_s for c in fills} == set(size.flows)
    assert {(c.variant, c.stop_rule) for c in fills} == {
        ("tactile-multi", "estimate"), ("tactile-multi", "interval"), ("tactile-multi", "lead"),
        ("fused-multi", "estimate"), ("fused-multi", "lead"),
    }  # fmt: skip
    assert len([c for c in cells if c.kind == "grasp"]) == 2 * len(size.grasp_targets)
    cells, ready = plans["table2-nograsp"]
    assert ready == p.table2_nograsp / "settings.json"
    assert {c.kind for c in cells} == {"fill"} and {c.flow_ml_s for c in cells} == {size.flows[0]}
    assert len(cells) == 2 * 2 * len(size.targets)  # two models, filter off / on


def test_a_stage_waits_for_what_another_lane_makes_and_stops_when_that_lane_fails(
    tmp_path: Path,
) -> None:
    made, copy = tmp_path / "made.txt", tmp_path / "copy.txt"
    slow = "import sys, time; time.sleep(1.0); open(sys.argv[1], 'w').write('made')"
    use = "import sys; open(sys.argv[2], 'w').write(open(sys.argv[1]).read())"
    # the reading stage is in the first lane: without the wait it would start at once
    lanes = [
        [("use", [stages_mod.PYTHON, "-c", use, str(made), str(copy)], copy)],
        [("make", [stages_mod.PYTHON, "-c", slow, str(made)], made)],
    ]

    def run(st: object) -> list[str]:
        return stages_mod.run_lanes(
            st, [], lanes, needs=lambda n: ("make",) if n == "use" else (), parts={}, ready={}
        )

    assert run(stages_mod.Stages(tmp_path)) == []
    assert copy.read_text() == "made"

    made.unlink(), copy.unlink()
    (tmp_path / ".stage-make.json").unlink()
    lanes[1] = [("make", [stages_mod.PYTHON, "-c", "raise SystemExit(3)"], made)]
    failures = run(stages_mod.Stages(tmp_path))
    assert len(failures) == 1 and "make failed with exit code 3" in failures[0]
    assert not copy.exists()  # the reader stopped rather than running on nothing


def test_a_lane_run_alone_stops_at_a_stage_whose_input_the_other_lane_has_not_made(
    tmp_path: Path,
) -> None:
    """``--lane table1`` before the closed loop's recordings exist: the stages before the one
    that reads them run, that one stops its lane with a line naming what it lacks."""
    made, copy, first = tmp_path / "made.txt", tmp_path / "copy.txt", tmp_path / "first.txt"
    write = "import sys; open(sys.argv[1], 'w').write('made')"
    use = "import sys; open(sys.argv[2], 'w').write(open(sys.argv[1]).read())"
    lane = [
        ("before", [stages_mod.PYTHON, "-c", write, str(first)], first),
        ("use", [stages_mod.PYTHON, "-c", use, str(made), str(copy)], copy),
    ]

    def run() -> list[str]:
        return stages_mod.run_lanes(
            stages_mod.Stages(tmp_path),
            [],
            [lane],
            needs=lambda n: ("make",) if n == "use" else (),
            parts={},
            ready={},
        )

    failures = run()
    assert len(failures) == 1
    assert (
        "use needs the output of make, made in the other lane: run that lane first" in failures[0]
    )
    assert first.read_text() == "made" and not copy.exists()

    # the other lane's invocation made it: the same command goes on from there
    stages_mod.Stages(tmp_path).run(
        "make", [stages_mod.PYTHON, "-c", write, str(made)], produces=made
    )
    assert run() == []
    assert copy.read_text() == "made"
