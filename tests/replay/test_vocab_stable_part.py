"""One event vocabulary and one stable part: vt-replay scores its estimates over exactly the
tactile frames vt-label takes its labels from, and the names agree with the protocol."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from labeling.config import LabelConfig
from labeling.trial import label_bytes
from recorder.batch import run_batch
from recorder.config import RecordConfig
from replay.controllers import GraspPlans
from replay.estimator import Estimator
from replay.pipeline import Pipeline
from replay.replayer import replay_log
from schemas.events import (
    ABORT_KINDS,
    END_PHASES,
    EVENT_KINDS,
    FLAG_KINDS,
    SETTLE_S,
    STABLE_PHASES,
    EventMark,
    kind_name,
)
from schemas.log import open_log
from schemas.messages import TrialEvent
from schemas.tactile import BASELINE_PHASE
from schemas.topics import PHASES
from tests.support.replay import tiny_checkpoint
from tests.support.training import one_thread  # noqa: F401  (one torch thread in this module)


def test_every_event_kind_is_named_and_the_phases_are_the_protocols() -> None:
    kinds = set(TrialEvent.Kind.values()) - {TrialEvent.KIND_UNSPECIFIED}
    assert set(EVENT_KINDS) == kinds
    assert {*FLAG_KINDS, *ABORT_KINDS} < set(EVENT_KINDS.values())
    assert kind_name(99) == "annotation"
    assert {*STABLE_PHASES, *END_PHASES, BASELINE_PHASE} < set(PHASES)
    assert LabelConfig().settle_s == SETTLE_S
    slip = EventMark.of(7, TrialEvent(kind=TrialEvent.SLIP, text="x"))
    assert slip == EventMark(7, "slip", "")


@pytest.mark.slow
def test_the_replay_scores_over_the_labelers_stable_part(tmp_path: Path) -> None:
    cfg = RecordConfig(
        out=tmp_path / "raw", rig="sim", trials=1, seed=2, fill_to_ml=40, flow_ml_s=15,
        hold_s=0.5, quiet=True,
    )  # fmt: skip
    assert not run_batch(cfg).error
    path = tmp_path / "raw" / "trial_0000.mcap"
    data = path.read_bytes()
    labelled = label_bytes(
        data, path=path, sha256=hashlib.sha256(data).hexdigest(), config=LabelConfig()
    )
    counts = labelled.entry.counts
    assert counts["duplicate_tactile"] == counts["bad_tactile"] == 0
    n_stable = counts["tactile"] - counts["outside_stable"]

    estimator = Estimator.load(tiny_checkpoint(tmp_path), threads=1)
    pipeline = Pipeline(estimator, target_ml=None, plans=GraspPlans.around(4.0))
    result = replay_log(open_log(path), pipeline)
    assert len(result.times_ns) == counts["tactile"]
    assert 0 < int(result.stable.sum()) == n_stable < counts["tactile"]
    pairs = np.asarray(labelled.table.column("log_time_ns").to_pylist(), dtype=np.int64)
    assert isinstance(labelled.table, pa.Table) and pairs.size > 0
    assert set(pairs.tolist()) <= set(result.times_ns[result.stable].tolist())
