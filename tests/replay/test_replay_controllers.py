"""The pump law (eq. 4.1) and the grasp plans (eq. 4.2)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from replay.controllers import (
    THETA1_ML,
    THETA2_ML,
    GraspController,
    GraspPlans,
    PumpController,
    grasp_plans_from_config,
    pump_on,
)
from schemas.errors import ConfigError

volumes = st.floats(min_value=-50, max_value=500, allow_nan=False)


@given(target=st.floats(min_value=0, max_value=300), estimate=volumes)
def test_pump_is_off_exactly_when_the_estimate_reaches_the_target(
    target: float, estimate: float
) -> None:
    assert pump_on(target, estimate) == (estimate < target)


def test_pump_stops_on_a_nan_estimate() -> None:
    assert pump_on(80.0, math.nan) is False


@given(st.lists(volumes, min_size=1, max_size=40), st.floats(min_value=0, max_value=300))
def test_latched_pump_controller_stays_off_after_the_first_stop(
    estimates: list[float], target: float
) -> None:
    ctl = PumpController(target, latch=True)
    commands = [ctl.step(v, time_ns=i) for i, v in enumerate(estimates)]
    first_off = next((i for i, v in enumerate(estimates) if v >= target), None)
    if first_off is None:
        assert all(commands)
        assert not ctl.stopped
    else:
        assert all(commands[:first_off])
        assert not any(commands[first_off:])
        assert ctl.stopped_at_ml == estimates[first_off]
        assert ctl.stop_time_ns == first_off


@given(
    st.lists(volumes, min_size=1, max_size=40),
    st.floats(min_value=0, max_value=300),
    st.floats(min_value=0, max_value=30),
)
def test_the_interval_rule_stops_when_the_lower_end_reaches_the_target(
    estimates: list[float], target: float, half_width: float
) -> None:
    ctl = PumpController(target, rule="interval")
    commands = [
        ctl.step(v, time_ns=i, low_ml=v - half_width, high_ml=v + half_width)
        for i, v in enumerate(estimates)
    ]
    first_off = next((i for i, v in enumerate(estimates) if v - half_width >= target), None)
    if first_off is None:
        assert all(commands) and not ctl.stopped
    else:
        assert all(commands[:first_off]) and not any(commands[first_off:])
        assert ctl.stopped_at_ml == estimates[first_off]
        assert ctl.stopped_at_low_ml == estimates[first_off] - half_width
        assert ctl.stopped_at_high_ml == estimates[first_off] + half_width


def test_the_interval_rule_stops_on_a_missing_bound_and_unknown_rules_are_refused() -> None:
    assert PumpController(50.0, rule="interval").step(80.0, time_ns=0) is False
    with pytest.raises(ConfigError, match="stop rule 'upper'"):
        PumpController(50.0, rule="upper")


def test_unlatched_pump_controller_follows_the_law_every_step() -> None:
    ctl = PumpController(50.0, latch=False)
    assert [ctl.step(v, time_ns=0) for v in (10, 60, 40, 50)] == [True, False, True, False]


@given(
    st.lists(volumes, min_size=1, max_size=40),
    st.floats(min_value=0, max_value=300),
    st.floats(min_value=0, max_value=2),
    st.floats(min_value=0.5, max_value=20),
)
def test_the_lead_stops_when_the_estimate_plus_the_flow_in_the_dead_time_reaches_the_target(
    estimates: list[float], target: float, lead_s: float, flow: float
) -> None:
    ctl = PumpController(target, lead_s=lead_s)
    commands = [ctl.step(v, time_ns=i, flow_ml_s=flow) for i, v in enumerate(estimates)]
    first_off = next((i for i, v in enumerate(estimates) if v + flow * lead_s >= target), None)
    if first_off is None:
        assert all(commands) and not ctl.stopped
    else:
        assert all(commands[:first_off]) and not any(commands[first_off:])
        assert ctl.stopped_at_ml == estimates[first_off]  # the estimate, not estimate + lead


def test_a_zero_lead_or_no_flow_is_the_papers_law_and_a_bad_lead_is_refused() -> None:
    # 0.35 s at 15 ml/s is 5.25 ml: 75 ml stops for an 80 ml target only with the lead
    assert PumpController(80.0, lead_s=0.35).step(75.0, time_ns=0, flow_ml_s=15.0) is False
    assert PumpController(80.0, lead_s=0.35).step(75.0, time_ns=0, flow_ml_s=0.0) is True
    assert PumpController(80.0, lead_s=0.35).step(75.0, time_ns=0, flow_ml_s=math.nan) is True
    assert PumpController(80.0).step(79.9, time_ns=0, flow_ml_s=15.0) is True
    for bad in (-0.1, math.nan, 6.0):
        with pytest.raises(ConfigError, match="stop lead"):
            PumpController(80.0, lead_s=bad)


def test_a_confirmed_stop_waits_for_consecutive_steps_at_the_target() -> None:
    # one high reading (the noise that carried it over) does not stop the pump; two do
    readings = [70.0, 81.0, 78.0, 79.0, 80.5, 82.0, 79.0]
    ctl = PumpController(80.0, confirm_steps=2)
    commands = [ctl.step(v, time_ns=i) for i, v in enumerate(readings)]
    assert commands == [True, True, True, True, True, False, False]
    assert ctl.stopped_at_ml == 82.0 and ctl.stop_time_ns == 5  # at the confirming step
    paper = PumpController(80.0)
    assert [paper.step(v, time_ns=i) for i, v in enumerate(readings)][:2] == [True, False]
    assert paper.stopped_at_ml == 81.0
    # a NaN estimate stops the pump at once, confirmed or not
    nan = PumpController(80.0, confirm_steps=3)
    assert nan.step(10.0, time_ns=0) is True and nan.step(math.nan, time_ns=1) is False
    # unlatched (vt-replay): "off" holds once confirmed and ends when the law says on again
    free = PumpController(80.0, latch=False, confirm_steps=2)
    got = [free.step(v, time_ns=i) for i, v in enumerate([81.0, 81.0, 79.0, 81.0, 81.0])]
    assert got == [True, False, True, True, False] and free.stop_time_ns == 1
    for bad in (0, 11):
        with pytest.raises(ConfigError, match="stop confirmation must be 1 to 10 steps"):
            PumpController(80.0, confirm_steps=bad)


@pytest.mark.parametrize("target", [-1.0, math.nan, math.inf])
def test_pump_controller_refuses_a_bad_target(target: float) -> None:
    with pytest.raises(ConfigError, match="target volume"):
        PumpController(target)


def test_grasp_plan_thresholds_are_the_papers() -> None:
    assert (THETA1_ML, THETA2_ML) == (50.0, 100.0)
    plans = GraspPlans.around(10.0)
    assert plans.plan_for(0.0).name == "light"
    assert plans.plan_for(49.999).name == "light"
    assert plans.plan_for(50.0).name == "medium"
    assert plans.plan_for(75.0).name == "medium"
    assert plans.plan_for(100.0).name == "medium"
    assert plans.plan_for(100.001).name == "heavy"
    assert plans.plan_for(math.nan).name == "medium"


@given(a=volumes, b=volumes)
def test_grip_force_never_decreases_with_volume(a: float, b: float) -> None:
    plans = GraspPlans.around(4.0, max_force_n=20.0)
    lo, hi = sorted((a, b))
    assert plans.plan_for(lo).force_n <= plans.plan_for(hi).force_n


def test_default_plans_scale_the_nominal_force_and_respect_the_maximum() -> None:
    plans = GraspPlans.around(10.0, max_force_n=14.0)
    assert plans.light.force_n == pytest.approx(6.0)
    assert plans.medium.force_n == 10.0
    assert plans.heavy.force_n == 14.0


def test_plans_from_the_rig_config_grasp_table() -> None:
    cfg = {"grasp": {"light_force_n": 2, "heavy_force_n": 9.5, "theta2_ml": 90}}
    plans = grasp_plans_from_config(cfg, nominal_force_n=4.0)
    assert (plans.light.force_n, plans.medium.force_n, plans.heavy.force_n) == (2.0, 4.0, 9.5)
    assert plans.theta2_ml == 90.0
    nested = grasp_plans_from_config({"sim": {"grasp": {"light_force_n": 1.0}}}, nominal_force_n=4)
    assert nested.light.force_n == 1.0
    assert grasp_plans_from_config({}, nominal_force_n=4.0) == GraspPlans.around(4.0)


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"grasp": {"heavy_force": 3}}, "unknown keys"),
        ({"grasp": {"light_force_n": "x"}}, "must be a number"),
        ({"grasp": {"light_force_n": 9, "medium_force_n": 5}}, "must not decrease"),
        ({"grasp": {"theta1_ml": 120}}, "theta1 < theta2"),
        ({"grasp": 3}, "must be a table"),
    ],
)
def test_bad_grasp_tables_are_config_errors(table: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        grasp_plans_from_config(table, nominal_force_n=4.0)


def test_grasp_controller_reports_only_changes() -> None:
    ctl = GraspController(GraspPlans.around(4.0), hysteresis_ml=0.0)
    seen = [ctl.step(v, time_ns=i) for i, v in enumerate([10, 20, 60, 70, 120, 130])]
    names = [None if p is None else p.name for p in seen]
    assert names == ["light", None, "medium", None, "heavy", None]
    assert [(t, p.name) for t, p in ctl.changes] == [(0, "light"), (2, "medium"), (4, "heavy")]


def test_grasp_hysteresis_keeps_a_plan_until_the_volume_is_past_the_threshold_by_its_width() -> (
    None
):
    # an estimate swinging around theta2 by less than the hysteresis keeps the plan
    ctl = GraspController(GraspPlans.around(4.0), hysteresis_ml=5.0)
    volumes = [90, 101, 98, 104, 99, 106, 101, 96, 94, 49, 46, 44, 20]
    names = [getattr(ctl.step(v, time_ns=i), "name", None) for i, v in enumerate(volumes)]
    assert names == [
        "medium",
        None,
        None,
        None,
        None,
        "heavy",
        None,
        None,
        "medium",
        None,
        None,
        "light",
        None,
    ]
    # the paper's law, hysteresis 0, flips at every crossing
    paper = GraspController(GraspPlans.around(4.0), hysteresis_ml=0.0)
    flips = [paper.step(v, time_ns=i) for i, v in enumerate([99, 101, 99, 101])]
    assert [p.name for p in flips if p] == ["medium", "heavy", "medium", "heavy"]
    with pytest.raises(ConfigError, match="hysteresis"):
        GraspController(hysteresis_ml=-1.0)


@given(st.lists(volumes, min_size=2, max_size=60), st.floats(min_value=0.5, max_value=20))
def test_grasp_hysteresis_changes_the_plan_only_past_a_threshold_by_its_width(
    series: list[float], width: float
) -> None:
    ctl = GraspController(GraspPlans.around(4.0), hysteresis_ml=width)
    for i, v in enumerate(series):
        before = ctl.current
        after = ctl.step(v, time_ns=i)
        if before is None or after is None:
            continue
        up = ctl._level(after) > ctl._level(before)
        assert ctl.plans.plan_for(v - width if up else v + width) == after
