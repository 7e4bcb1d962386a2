"""Physics of the simulated rig, each test able to fail if the model is wrong.

Trials are run by the recorder's protocol (``recorder.protocol.run_trial`` through
tests/support/sim.py), with its phase times; the assertions use what the rig publishes (tactile frames, events) or
quantities with a closed-form expectation (frustum volume, sloshing frequency).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from recorder.protocol import ProtocolConfig
from rigs.rig import TrialSpec
from rigs.sim import SimConfig, SimRig
from rigs.sim.cup import G_M_S2, CupGeometry, level_mm, slosh_omega_rad_s
from rigs.sim.world import Draws, World
from schemas import vt_liquid_pb2 as pb
from schemas.tactile import BX, BZ
from tests.support.sim import Recording, drive_trial, grasp_and_lift, new_rig


def _weight_n(rec: Recording, rig: SimRig) -> float:
    return (
        (
            rig.config.cup.mass_g
            + rec.metadata["premeasured_volume_ml"] * rig.config.liquid.density_kg_m3 * 1e-3
        )
        * 1e-3
        * G_M_S2
    )


# -- container and level ------------------------------------------------------------------


def test_brim_volume_is_the_frustum_volume() -> None:
    cfg = SimConfig().cup
    geo = CupGeometry.from_config(cfg)
    r1 = cfg.bottom_diameter_mm / 2 - geo.wall_mm
    r2 = cfg.top_diameter_mm / 2 - geo.wall_mm
    exact_ml = math.pi * cfg.height_mm / 3 * (r1 * r1 + r1 * r2 + r2 * r2) * 1e-3
    assert geo.brim_volume_ml() == pytest.approx(exact_ml, rel=1e-4)
    assert 230 < exact_ml < 260  # ~250 ml cup of the paper's kind
    # the wall thickness follows from mass, density and surface area
    assert 0.4 < geo.wall_mm < 0.8


def test_level_rises_monotonically_with_volume_at_every_grip() -> None:
    geo = CupGeometry.from_config(SimConfig().cup)
    k = geo.squeeze_stiffness_n_per_mm(45.0)
    volumes = np.linspace(0.5, 200.0, 60)
    for force in (0.0, 3.0, 10.0):
        table = geo.level_table(geo.squeeze_mm(force, k), 45.0)
        levels = [level_mm(table, geo.z_grid, v) for v in volumes]
        assert np.all(np.diff(levels) > 0)


def test_level_rises_with_grip_force_at_fixed_volume() -> None:
    # end to end: the same trial closed at increasing force, the squeezed cup's level read back
    levels = []
    for force in (1.0, 4.0, 8.0, 14.0):
        rig = new_rig()
        md = rig.begin_trial(TrialSpec(trial_id="g", volume_ml=100.0, seed=11))
        rig.gripper.command(
            position_m=0.0, speed_m_s=0.05, force_n=force - md["grip_force_perturbation_n"]
        )
        rig.wait(1.5)
        world = rig.world
        assert world is not None
        world.refresh_geometry()
        assert world.force_n == pytest.approx(force, rel=0.05)
        levels.append(world.level_mm)
        rig.end_trial()
    assert all(b > a for a, b in itertools.pairwise(levels)), levels
    assert levels[-1] - levels[0] > 0.2  # a measurable rise, not rounding


# -- magnetic skin --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def weight_trials() -> list[tuple[float, float]]:
    """(carried weight N, mean Bx change uT) over trials of different volumes and seeds."""
    out = []
    for i, volume in enumerate(np.linspace(0.0, 150.0, 8)):
        rig = new_rig()
        rec = drive_trial(
            rig,
            volume_ml=float(volume),
            seed=100 + i,
            force_n=4.0,
            compensate_perturbation=True,
            hold_s=1.5,
        )
        out.append((_weight_n(rec, rig), rec.hold_change(BX)))
    return out


@pytest.mark.slow
def test_mean_bx_tracks_carried_weight(weight_trials: list[tuple[float, float]]) -> None:
    w, bx = np.array(weight_trials).T
    slope, _ = np.polyfit(w, bx, 1)
    assert slope > 20.0, f"Bx gains {slope:.1f} uT per N of weight"
    assert np.corrcoef(w, bx)[0, 1] > 0.93
    # from empty to full the change dwarfs the per-grasp nuisance
    assert bx[-1] - bx[0] > 30.0


@pytest.mark.slow
def test_mean_bz_tracks_grip_force() -> None:
    bz = []
    reported = []
    for force in (1.0, 2.0, 4.0, 8.0):
        rig = new_rig()
        rec = drive_trial(
            rig, volume_ml=60.0, seed=7, force_n=force, compensate_perturbation=True, hold_s=1.5
        )
        bz.append(rec.hold_change(BZ))
        states = [m.force_n for _t, m in rec.of("/gripper/state") if m.object_detected]
        reported.append(float(np.median(states)))
    assert all(b > a for a, b in itertools.pairwise(bz)), bz
    assert bz[-1] > 4 * bz[0]
    assert reported == pytest.approx([1.0, 2.0, 4.0, 8.0], rel=0.1)


def test_lift_shows_in_bx() -> None:
    rig = new_rig()
    rec = drive_trial(rig, volume_ml=120.0, seed=3, hold_s=1.0)
    t, x = rec.tactile()
    bx = x[:, list(BX)].mean(axis=1)
    # the protocol's settle: the cup grasped on the table, after contact and before the lift
    settled = t >= rec.phases["lift"] - ProtocolConfig().settle_s
    before = bx[settled & (t < rec.phases["lift"])].mean()
    lifted = bx[(t >= rec.phases["lift"]) & (t < rec.phases["lift"] + 0.4)].max()
    assert lifted - before > 20.0


# -- slip and deformation ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def slip_pair() -> tuple[Recording, Recording, float]:
    """The same full-cup trial gripped below and above the static friction limit."""
    probe = new_rig()
    md = probe.begin_trial(TrialSpec(trial_id="p", volume_ml=150.0, seed=21))
    weight = (
        (probe.config.cup.mass_g + 150.0 * probe.config.liquid.density_kg_m3 * 1e-3) * 1e-3 * G_M_S2
    )
    limit_n = weight / md["friction_limit_per_newton_grip"]
    probe.end_trial()
    below, above = (
        drive_trial(
            new_rig(),
            volume_ml=150.0,
            seed=21,
            force_n=fraction * limit_n,
            compensate_perturbation=True,
            hold_s=2.0,
        )
        for fraction in (0.75, 1.6)
    )
    return below, above, limit_n


def test_slip_occurs_above_the_friction_limit_and_not_below(
    slip_pair: tuple[Recording, Recording, float],
) -> None:
    below, above, limit_n = slip_pair
    assert 0.3 < limit_n < 2.0  # a few newtons hold a full plastic cup
    assert below.events(pb.TrialEvent.SLIP), "no slip with too little grip"
    assert below.outcome["events"]["slip"] >= 1
    assert below.sink_mm > 2.0
    assert not above.events(pb.TrialEvent.SLIP)
    assert above.outcome["events"]["slip"] == 0
    assert above.sink_mm < 0.5


def test_stick_slip_vibrates_bx(slip_pair: tuple[Recording, Recording, float]) -> None:
    below, above, _ = slip_pair

    def roughness(rec: Recording) -> float:
        t, x = rec.tactile()
        bx = x[:, list(BX)].mean(axis=1)
        sel = (t > rec.phases["lift"] + 0.5) & (t < rec.phases["release"])
        return float(np.std(np.diff(bx[sel])))

    assert roughness(below) > 2.0 * roughness(above)


def test_excessive_grip_deforms_the_cup() -> None:
    hard = drive_trial(
        new_rig(), volume_ml=20.0, seed=5, force_n=15.0, compensate_perturbation=True, hold_s=0.5
    )
    soft = drive_trial(
        new_rig(), volume_ml=20.0, seed=5, force_n=4.0, compensate_perturbation=True, hold_s=0.5
    )
    events = hard.events(pb.TrialEvent.DEFORMATION)
    assert len(events) == 1 and "deformation" in events[0].text
    assert hard.outcome["events"]["deformation"] == 1
    assert not soft.events(pb.TrialEvent.DEFORMATION)


# -- liquid ---------------------------------------------------------------------------------


def test_slosh_rings_at_the_cylinder_frequency_and_decays() -> None:
    rig = new_rig()
    grasp_and_lift(rig, TrialSpec(trial_id="s", volume_ml=100.0, seed=4))
    rig.arm.move(dy_m=0.04)
    rig.wait(0.6)  # the move itself
    world = rig.world
    assert world is not None
    samples = []
    for _ in range(1200):  # 2 s at the physics rate
        rig.wait(1.0 / 600)
        samples.append(world.slope_y)
    s = np.array(samples) - np.mean(samples)
    crossings = np.nonzero(np.diff(np.sign(s)) != 0)[0]
    f_measured = (len(crossings) - 1) / 2 / ((crossings[-1] - crossings[0]) / 600)
    # first antisymmetric mode of a cylinder of the section's radius across the move
    h = world.level_mm * 1e-3
    r = float(world.semi_y[int(world.level_mm / 0.5)]) * 1e-3
    f_expected = math.sqrt(G_M_S2 * 1.8412 / r * math.tanh(1.8412 * h / r)) / (2 * math.pi)
    assert f_measured == pytest.approx(f_expected, rel=0.05)
    assert 3.0 < f_expected < 5.0
    first, second = np.abs(s[:600]).max(), np.abs(s[600:]).max()
    assert second < first  # damped


def test_the_liquid_geometry_is_refreshed_by_the_physics_alone_not_by_the_camera() -> None:
    # The level and the sloshing mode were once refreshed only when the camera drew a frame, so a
    # camera-free rig's physics differed. A bare World, stepped without a rig or a renderer: they
    # still follow the volume, refreshed every geometry period on the physics path.
    cfg = SimConfig()
    geo = CupGeometry.from_config(cfg.cup)
    draws = Draws(
        volume_ml=0.0,
        grip_force_perturbation_n=0.0,
        contact_offset_along_gravity_mm=0.0,
        contact_offset_along_finger_mm=0.0,
        mu_static=0.9,
        mu_kinetic=0.7,
    )
    rngs = np.random.default_rng(1), np.random.default_rng(2)
    world = World(cfg, geo, draws, pump_rng=rngs[0], liquid_rng=rngs[1])
    assert world.geometry_every == cfg.physics_rate_hz // cfg.geometry_rate_hz == 20
    world.pump.command(0.0, on=True, flow_ml_s=10.0)  # the cup on the table, under the nozzle
    levels = []
    for _ in range(4 * cfg.physics_rate_hz):
        world.step()
        if world.n % world.geometry_every == 0:
            assert world.level_mm == level_mm(world.table_ml, geo.z_grid, world.volume_ml)
            levels.append(world.level_mm)
    assert world.volume_ml > 25.0 and levels[-1] > 10.0
    assert np.all(np.diff(levels) >= 0) and len(set(levels)) > 50
    r = float(world.semi_x[int(world.level_mm / 0.5)])
    omega = slosh_omega_rad_s(r, world.level_mm)
    assert world.slosh_frequency_hz[0] == pytest.approx(omega / (2 * math.pi))


def test_ground_truth_is_the_exact_integral_of_the_delivered_flow() -> None:
    rig = new_rig()
    md = grasp_and_lift(
        rig, TrialSpec(trial_id="f", scenario="fill", volume_ml=20.0, seed=8), lift_s=0.8
    )
    world = rig.world
    assert world is not None
    start = world.volume_ml
    pumped = 0.0
    rig.pump.set(on=True, flow_ml_s=5.0)
    for _ in range(4 * 600):
        rig.wait(1.0 / 600)
        pumped += world.nozzle_flow_ml_s / 600
    rig.pump.set(on=False)
    for _ in range(600):
        rig.wait(1.0 / 600)
        pumped += world.nozzle_flow_ml_s / 600
        # nothing is lost or made: in the cup, or still falling from the nozzle
        assert world.volume_ml + world.in_flight_ml == pytest.approx(start + pumped, abs=1e-9)
    assert world.nozzle_flow_ml_s == 0.0 and world.in_flight_ml == 0.0
    assert rig.ground_truth_ml() == pytest.approx(start + pumped, abs=1e-9)
    # latency, ramp and fall time delay the start; calibration scales the flow
    assert 15.0 < pumped < 22.0
    assert pumped == pytest.approx(5.0 * md["pump_calibration"] * 4.0, rel=0.12)


def test_closed_loop_stop_lands_near_the_target() -> None:
    rig = new_rig()
    rec = drive_trial(rig, volume_ml=10.0, seed=9, fill_flow_ml_s=8.0, fill_to_ml=50.0, hold_s=1.0)
    final = rec.outcome["final_measured_volume_ml"]
    # after the stop the cup still gets: up to one tactile period of flow (the controller looks at
    # 10 Hz), the off latency, the ramp-down (flow x time constant) and the water still falling
    p = rig.config.pump
    fall_s = math.sqrt(2 * (p.nozzle_height_mm - 90.0) * 1e-3 / G_M_S2)
    tail_ml = 8.0 * 1.1 * (0.1 + p.off_latency_s + p.ramp_time_constant_s + fall_s)
    assert 50.0 <= final <= 50.0 + tail_ml
    gt = [m.volume_ml for _t, m in rec.of("/ground_truth/volume")]
    assert np.all(np.diff(gt) >= 0) and gt[-1] == pytest.approx(final)
