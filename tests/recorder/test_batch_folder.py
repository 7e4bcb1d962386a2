"""The batch folder that vt-record and vt-fill share: ids, recorded trials, lock, settings file,
the trial loop and Ctrl-C."""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path

import pytest

from recorder.batch_folder import (
    BatchLock,
    batch_id,
    read_settings_file,
    recorded,
    run_trials,
    sigint_stops,
    trial_id,
    write_settings_file,
)
from recorder.protocol import StopSignal
from schemas.errors import ConfigError


def test_one_id_scheme_for_both_commands() -> None:
    assert batch_id(rig="sim", kind="static", seed=3) == "sim-static-s3"
    assert batch_id(rig="sim", kind="closedloop", seed=3, variant="-ab12") == (
        "sim-closedloop-s3-ab12"
    )
    assert re.fullmatch(
        r"hardware-closedloop-ab12-\d{8}T\d{6}Z",
        batch_id(rig="hardware", kind="closedloop", seed=3, variant="-ab12"),
    )
    assert trial_id("sim-static-s3", 7, prefix="trial_") == "sim-static-s3-0007"
    assert trial_id("b", 1, prefix="fill_", suffix="_grasp") == "b-0001_grasp"
    assert trial_id("", 7, prefix="trial_") == "trial_0007"  # a batch from before batch ids


def test_recorded_lists_the_trials_and_variants_by_name(tmp_path: Path) -> None:
    for name in ("fill_0000_grasp", "fill_0000_nograsp", "fill_0002", "fill_12345", "fill_x"):
        (tmp_path / f"{name}.mcap").write_bytes(b"")
    (tmp_path / "fill_0003_other.mcap").write_bytes(b"")
    found = recorded(tmp_path, prefix="fill_", suffixes=("", "_grasp", "_nograsp"))
    assert found == {0: {"_grasp", "_nograsp"}, 2: {""}, 12345: {""}}
    assert recorded(tmp_path / "missing", prefix="fill_") == {}


def test_one_writer_per_folder_and_batch_json_is_written_once(tmp_path: Path) -> None:
    with BatchLock(tmp_path, command="vt-fill") as lock:
        assert lock.held and not lock.create()
        with pytest.raises(ConfigError, match="another vt-fill is writing this batch"):
            BatchLock(tmp_path, command="vt-fill")
    new = BatchLock(tmp_path / "new", command="vt-record")
    assert not new.held and not (tmp_path / "new").exists()
    assert new.create() and new.held
    new.close()
    path = tmp_path / "batch.json"
    write_settings_file(path, '{"seed": 1}\n')
    write_settings_file(path, '{"seed": 2}\n')
    assert read_settings_file(path) == {"seed": 1}
    path.write_text("[1]")
    with pytest.raises(ConfigError, match="not an object"):
        read_settings_file(path)


def test_the_trial_loop_stops_at_an_interrupt_or_a_failure() -> None:
    stop = StopSignal()
    run = run_trials(["complete", "incomplete", "complete"], str, status=str, stop=stop)
    assert run.done == ["complete", "incomplete"] and run.failed == "incomplete"
    run = run_trials(["complete", "interrupted", "complete"], str, status=str, stop=stop)
    assert run.interrupted and run.failed is None and len(run.done) == 2

    def record(item: str) -> str:
        stop.request("interrupted", "Ctrl-C")
        return item

    run = run_trials(["complete", "complete"], record, status=str, stop=stop)
    assert run.interrupted and run.done == ["complete"]


def test_ctrl_c_is_handled_even_when_sigint_was_inherited_ignored() -> None:
    """A process started with SIGINT ignored gets no KeyboardInterrupt from Python; the batch's
    handler is installed over it, and the ignored disposition comes back afterwards."""
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        stop = StopSignal()
        with sigint_stops(stop):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)  # the handler runs at once; the sleep only bounds the wait
            assert stop.is_set() and stop.status == "interrupted"
            with pytest.raises(KeyboardInterrupt):  # the second Ctrl-C
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(5)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)
