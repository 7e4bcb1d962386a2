"""``vt-record --rig sim --config``: the shipped sim configs record, and both shapes of file work.

A file is a rig config (a ``[sim]`` table, ``[rig] kind = "sim"`` optional) or a sim settings
file (the simulator's settings at the top level, like ``configs/sim_default.toml``); the rule is
``rigs.hardware.config.config_shape``.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest

from recorder.cli import record_main
from rigs.hardware.config import (
    SIM_SETTINGS_KEYS,
    config_shape,
    load_rig_config,
    parse_rig_config,
)
from rigs.sim import SimConfig
from schemas.log import open_log

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SIM_CONFIGS = sorted(p.name for p in CONFIGS.glob("sim_*.toml"))
QUICK = ["--hold-s", "0.2", "-q"]


def _record(config: Path, out: Path, *extra: str) -> dict[str, Any]:
    """Record one short trial with ``config``; the log's rig config."""
    assert (
        record_main(["--rig", "sim", "--config", str(config), "--out", str(out), *QUICK, *extra])
        == 0
    )
    log = open_log(out / "trial_0000.mcap")
    assert log.status == "complete"
    return log.metadata.rig_config


def _settings(path: Path) -> dict[str, Any]:
    """The simulator's settings a shipped file sets: its [sim] table, or its top level."""
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    return data.get("sim", data) if "rig" in data or "sim" in data else data


def _held(settings: dict[str, Any], rig_config: dict[str, Any], where: str = "") -> None:
    for key, value in settings.items():
        if isinstance(value, dict):
            _held(value, rig_config[key], f"{where}{key}.")
        else:
            want = None if value == "off" else value  # TOML's word for an unset fault time
            assert rig_config[key] == want, f"{where}{key}"


def test_the_project_ships_the_sim_configs_users_try() -> None:
    assert SIM_CONFIGS == [
        "sim_default.toml",
        "sim_harsh.toml",
        "sim_skin_swap.toml",
        "sim_stiff_cup.toml",
    ]


@pytest.mark.parametrize("name", SIM_CONFIGS)
def test_each_shipped_sim_config_records_and_its_log_holds_the_change(
    tmp_path: Path, name: str
) -> None:
    path = CONFIGS / name
    assert path.read_text(encoding="utf-8").startswith("# "), "a header says what it changes"
    rig_config = _record(path, tmp_path / "raw")
    settings = _settings(path)
    assert settings
    _held(settings, rig_config)


def test_the_shipped_shifts_are_the_stated_factors_of_the_defaults(tmp_path: Path) -> None:
    default = SimConfig()
    assert _settings(CONFIGS / "sim_skin_swap.toml") == {"skin": {"sensor_seed": 777}}
    stiff = _settings(CONFIGS / "sim_stiff_cup.toml")["cup"]["youngs_modulus_mpa"]
    assert stiff == pytest.approx(1.2 * default.cup.youngs_modulus_mpa)
    harsh = _settings(CONFIGS / "sim_harsh.toml")
    assert harsh["skin"]["offset_sd_ut"] == pytest.approx(2 * default.skin.offset_sd_ut)
    assert harsh["skin"]["drift_ut_per_sqrt_s"] == pytest.approx(
        2 * default.skin.drift_ut_per_sqrt_s
    )
    assert harsh["contact"]["mu_static"] == pytest.approx(0.8 * default.contact.mu_static)
    assert harsh["contact"]["mu_kinetic"] == pytest.approx(0.8 * default.contact.mu_kinetic)


def test_the_top_level_of_a_sim_settings_file_is_sim_configs_fields() -> None:
    assert sorted(SIM_SETTINGS_KEYS) == sorted(f.name for f in fields(SimConfig))


@pytest.mark.parametrize(
    "text",
    [
        "[sim.cup]\nyoungs_modulus_mpa = 1800.0\n",  # a [sim] table alone
        '[rig]\nkind = "sim"\n\n[sim.cup]\nyoungs_modulus_mpa = 1800.0\n',
        '[rig]\nname = "bench"\n\n[sim.cup]\nyoungs_modulus_mpa = 1800.0\n',  # kind: --rig's
        "[cup]\nyoungs_modulus_mpa = 1800.0\n",  # a sim settings file
    ],
    ids=["sim-table", "rig-kind-sim", "rig-without-kind", "sim-settings"],
)
def test_both_shapes_of_sim_config_record(tmp_path: Path, text: str) -> None:
    config = tmp_path / "rig.toml"
    config.write_text(text, encoding="utf-8")
    rig_config = _record(config, tmp_path / "raw", "--no-camera")
    assert rig_config["cup"]["youngs_modulus_mpa"] == 1800.0


@pytest.mark.parametrize(
    ("rig", "text", "match"),
    [
        (
            "sim",
            '[rig]\nkind = "hardware"\n\n[sim.cup]\nyoungs_modulus_mpa = 1800.0\n',
            r'describes a hardware rig \(\[rig\] kind = "hardware"\) but --rig is sim: for the '
            r'simulated rig write \[rig\] kind = "sim"',
        ),
        (
            "sim",
            '[rig]\nkind = "sim"\n\n[faults]\nskin_freeze_after_s = 1.0\n',
            r"\[faults\] is a simulator setting: in a rig config it goes under \[sim\] "
            r"\(write \[sim\.faults\]\)",
        ),
        (
            "sim",
            "[sim]\n\n[cup]\nyoungs_modulus_mpa = 1800.0\n",
            r"\[cup\] is a simulator setting: .*\(write \[sim\.cup\]\)",
        ),
        (
            "sim",
            '[rig]\nkind = "sim"\n\n[camera]\nsource = 0\n',
            r"\[camera\] is a hardware device table, .*\(write \[sim\.camera\]\)",
        ),
        (
            "sim",
            '[camera]\nsource = 0\n[tactile]\nport = "/dev/ttyACM0"\n',
            r"\[tactile\] is a hardware rig's table, and --rig sim takes a rig config with a "
            r"\[sim\] table .* or the simulator's settings at the top level",
        ),
        (
            "hardware",
            "[cup]\nyoungs_modulus_mpa = 1800.0\n",
            r"describes a sim rig but --rig is hardware: use --rig sim",
        ),
        (
            "hardware",
            "[sim.cup]\nyoungs_modulus_mpa = 1800.0\n",
            r"missing table \[camera\]: .*\(a \[sim\] table is the simulated rig's: use --rig sim\)",
        ),
        ("sim", "[cup]\nyoungs = 1800.0\n", r"\[cup\] unknown key 'youngs'"),
        ("sim", "[sim.cup]\nyoungs = 1800.0\n", r"\[sim\.cup\] unknown key 'youngs'"),
    ],
    ids=[
        "hardware-kind-under-sim",
        "top-level-faults",
        "sim-table-beside-cup",
        "device-table-of-a-sim-rig",
        "hardware-tables-without-kind",
        "sim-settings-under-hardware",
        "sim-table-under-hardware",
        "settings-file-key",
        "sim-table-key",
    ],
)
def test_a_config_of_the_wrong_shape_is_one_line_saying_what_to_write(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], rig: str, text: str, match: str
) -> None:
    config = tmp_path / "rig.toml"
    config.write_text(text, encoding="utf-8")
    out = tmp_path / "raw"
    assert record_main(["--rig", rig, "--config", str(config), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"vt-record: error: {config}")
    assert re.search(match, err), err
    assert not out.exists(), "a refused config records nothing"


def test_a_sim_settings_file_is_known_by_its_keys_where_no_rig_is_given() -> None:
    # vt-fill reads a config's [grasp] table before it builds the rig.
    default = load_rig_config(CONFIGS / "sim_default.toml")
    assert default.kind == "sim" and default.sim["cup"]["youngs_modulus_mpa"] == 1500.0
    assert parse_rig_config("[camera]\nenabled = false\n", rig="sim").sim == {
        "camera": {"enabled": False}
    }
    assert config_shape({"camera": {"enabled": False}}) == "rig config"  # a hardware [camera]
    assert config_shape({"sim": {}}, rig="hardware") == "rig config"
