"""The TOML rig config: the example loads, and every kind of mistake is one line naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from rigs.hardware.config import (
    CameraConfig,
    RigConfig,
    TactileConfig,
    load_rig_config,
    parse_rig_config,
)
from schemas.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]

MINIMAL = """
[camera]
source = 0
[tactile]
port = "/dev/ttyACM0"
[gripper]
port = "/dev/ttyUSB0"
"""


def test_paper_rig_config_loads_with_every_device() -> None:
    cfg = load_rig_config(ROOT / "configs" / "paper_rig.toml")
    assert cfg.kind == "hardware"
    assert cfg.camera is not None and cfg.camera.source == 0 and cfg.camera.fourcc == "MJPG"
    assert cfg.camera.exposure is None  # "auto"
    assert cfg.tactile is not None and cfg.tactile.format == "binary"
    assert cfg.gripper is not None and cfg.gripper.device_id == 9
    assert (cfg.gripper.open_counts, cfg.gripper.closed_counts) == (3, 228)
    assert cfg.pump is not None and cfg.arm is not None and cfg.arm.host == "192.168.1.10"
    assert cfg.scale is None
    as_dict = cfg.to_dict()
    assert as_dict["gripper"]["port"] == "/dev/vt-gripper"
    assert "scale" not in as_dict  # absent sections are omitted, not null


def test_minimal_config_takes_documented_defaults() -> None:
    cfg = parse_rig_config(MINIMAL)
    assert cfg.camera == CameraConfig(source=0)
    assert cfg.tactile == TactileConfig(port="/dev/ttyACM0")
    assert cfg.tactile.scale_ut_per_count == (1.0,)
    assert cfg.gripper is not None and cfg.gripper.baudrate == 115200
    assert cfg.pump is None and cfg.arm is None


def test_per_channel_scale_list_is_kept() -> None:
    text = MINIMAL.replace(
        'port = "/dev/ttyACM0"', 'port = "/dev/ttyACM0"\nscale_ut_per_count = ' + str([0.5] * 27)
    )
    cfg = parse_rig_config(text)
    assert cfg.tactile is not None and cfg.tactile.scale_ut_per_count == (0.5,) * 27


def test_camera_region_is_kept_and_written_into_the_config_dict() -> None:
    cfg = parse_rig_config(_with("camera", "roi_px = [200, 60, 240, 400]"))
    assert cfg.camera is not None and cfg.camera.roi_px == (200, 60, 240, 400)
    assert cfg.to_dict()["camera"]["roi_px"] == [200, 60, 240, 400]
    assert "roi_px" not in parse_rig_config(MINIMAL).to_dict()["camera"]
    # The paper's rig shows it as a commented example only (a region is measured per rig).
    paper = (ROOT / "configs" / "paper_rig.toml").read_text(encoding="utf-8")
    assert "# roi_px = [" in paper
    example = paper.replace("# roi_px = [", "roi_px = [")
    loaded = parse_rig_config(example, source="paper_rig.toml")
    assert loaded.camera is not None and loaded.camera.roi_px is not None


def test_sim_config_needs_no_devices_and_passes_its_table_through() -> None:
    cfg = parse_rig_config('[rig]\nkind = "sim"\n[sim]\nnoise = 0.1\n')
    assert cfg == RigConfig(kind="sim", sim={"noise": 0.1}, source="<rig config>")


def _with(section: str, line: str) -> str:
    return MINIMAL.replace(f"[{section}]\n", f"[{section}]\n{line}\n")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (
            _with("tactile", "baud = 9600"),
            r"\[tactile\] unknown key 'baud'; did you mean 'baudrate'\?",
        ),
        (_with("camera", "fps = 0"), r"\[camera\] fps must be from 0.1 to 1000, got 0"),
        (
            _with("camera", 'fps = "thirty"'),
            r"\[camera\] fps must be a number from 0.1 to 1000, got 'thirty'",
        ),
        (_with("camera", "width = 640.5"), r"\[camera\] width must be a whole number"),
        (_with("camera", 'exposure = "dark"'), r"\[camera\] exposure must be \"auto\" or a number"),
        (_with("camera", 'fourcc = "MJPEG"'), r"\[camera\] fourcc must be four characters"),
        (
            _with("camera", "roi_px = [10, 20, 300]"),
            r"\[camera\] roi_px must be \[x, y, width, height\] in pixels \(four whole numbers\)",
        ),
        (_with("camera", "roi_px = [10, 20, 300.5, 200]"), r"\[camera\] roi_px must be \[x, y,"),
        (_with("camera", 'roi_px = "all"'), r"\[camera\] roi_px must be \[x, y,"),
        (_with("camera", "roi_px = [-1, 0, 100, 100]"), r"\[camera\] roi_px must start inside"),
        (_with("camera", "roi_px = [0, 0, 4, 100]"), r"\[camera\] roi_px must be at least 8 x 8"),
        (
            _with("camera", "roi_px = [400, 0, 300, 100]"),
            r"\[camera\] roi_px must lie inside the 640 x 480 frame .*got \[400, 0, 300, 100\]",
        ),
        (
            _with("camera", "width = 320\nheight = 240\nroi_px = [0, 100, 100, 200]"),
            r"roi_px must lie inside the 320 x 240 frame",
        ),
        (
            _with("tactile", 'format = "json"'),
            r"\[tactile\] format must be one of \"ascii\", \"binary\"",
        ),
        (
            _with("tactile", "scale_ut_per_count = [1.0, 2.0]"),
            r"scale_ut_per_count must be one number or a list of 27",
        ),
        (_with("tactile", "scale_ut_per_count = 0"), r"scale_ut_per_count must not be 0"),
        (_with("gripper", "device_id = 0"), r"\[gripper\] device_id must be from 1 to 247"),
        (_with("gripper", "max_force_n = 300"), r"\[gripper\] max_force_n must be from 20 to 235"),
        (
            _with("gripper", "open_counts = 200\nclosed_counts = 100"),
            r"closed_counts must be above open_counts",
        ),
        (_with("gripper", "reactivate = 1"), r"\[gripper\] reactivate must be true or false"),
        (MINIMAL.replace('port = "/dev/ttyUSB0"', ""), r"\[gripper\] missing required key 'port'"),
        (MINIMAL.replace("[camera]\nsource = 0\n", ""), r"missing table \[camera\]"),
        (
            MINIMAL + '[pump]\nport = "/dev/ttyUSB1"\ndefault_flow_ml_s = 50\n',
            r"\[pump\] default_flow_ml_s must be from 0 to 20",
        ),
        (
            MINIMAL + '[pump]\nport = "/dev/ttyUSB1"\ncalibration_tolerance_frac = 1.5\n',
            r"\[pump\] calibration_tolerance_frac must be from 0 to 1",
        ),
        (MINIMAL + "[arm]\nspeed_m_s = 0.1\n", r"\[arm\] missing required key 'host'"),
        (MINIMAL + '[scale]\nport = "/dev/ttyUSB2"\ncommand = " "\n', r"\[scale\] command must be"),
        (MINIMAL + '[grippr]\nport = "x"\n', r"unknown table \[grippr\]; did you mean 'gripper'\?"),
        ("camera = 3\n", r"'camera' must be a table"),
        ('[rig]\nkind = "robot"\n', r"\[rig\] kind must be one of \"hardware\", \"sim\""),
        ("[camera\nsource = 0\n", r"not valid TOML"),
    ],
)
def test_config_errors_are_one_line_and_name_the_key(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        parse_rig_config(text, source="rig.toml")
    message = str(info.value)
    assert message.startswith("rig.toml: ")
    assert "\n" not in message


def test_missing_config_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"no such rig config file"):
        load_rig_config(tmp_path / "absent.toml")


def test_the_hardware_docs_tables_are_the_config_fields() -> None:
    from schemas.settings_docs import refresh_doc_tables

    page = (ROOT / "docs" / "hardware.md").read_text(encoding="utf-8")
    assert page.count("<!-- settings-table rigs.hardware.config:") == 7
    assert refresh_doc_tables(page) == page, "run: python -m schemas.settings_docs docs/hardware.md"
