"""The simulated rig's config: defaults, TOML, round trips, and errors that name the key."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Any

import pytest

from rigs.sim import SimConfig
from schemas.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
DEFAULT_TOML = REPO / "configs" / "sim_default.toml"
SIMULATION_MD = REPO / "docs" / "simulation.md"


def test_documented_default_file_is_the_built_in_default() -> None:
    # configs/sim_default.toml documents every key; it must say exactly what the code does
    assert SimConfig.from_toml(DEFAULT_TOML) == SimConfig()


def test_documented_default_file_lists_every_key() -> None:
    import tomllib

    with DEFAULT_TOML.open("rb") as f:
        data = tomllib.load(f)

    def keys(obj: Any, prefix: str = "") -> set[str]:
        out: set[str] = set()
        for fld in dataclasses.fields(obj):
            value = getattr(obj, fld.name)
            if dataclasses.is_dataclass(value):
                out |= keys(value, f"{prefix}{fld.name}.")
            else:
                out.add(prefix + fld.name)
        return out

    def flat(d: dict, prefix: str = "") -> set[str]:
        out: set[str] = set()
        for k, v in d.items():
            out |= flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k}
        return out

    assert flat(data) == keys(SimConfig())


def test_to_dict_is_json_and_round_trips() -> None:
    cfg = SimConfig.from_dict(
        {"name": "bench", "cup": {"mass_g": 12.0}, "camera": {"position_mm": [5, -200, 190]}}
    )
    text = json.dumps(cfg.to_dict())
    again = SimConfig.from_dict(json.loads(text))
    assert again == cfg
    assert again.camera.position_mm == (5.0, -200.0, 190.0)
    assert again.cup.mass_g == 12.0


def test_integers_are_accepted_for_float_keys() -> None:
    assert SimConfig.from_dict({"pump": {"nominal_flow_ml_s": 6}}).pump.nominal_flow_ml_s == 6.0


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (
            {"cup": {"heigth_mm": 90}},
            r"\[cup\] unknown key 'heigth_mm'; did you mean 'height_mm'\? \(known keys: ",
        ),
        ({"skn": {}}, r"unknown key 'skn'; did you mean 'skin'\?"),
        ({"skin": {"noise_xy_ut": "low"}}, r"\[skin\] noise_xy_ut must be a number \(at least 0\)"),
        ({"skin": {"noise_xy_ut": True}}, r"\[skin\] noise_xy_ut must be a number \(at least 0\)"),
        ({"camera": {"width": 640.5}}, r"\[camera\] width must be a whole number from 16 to 4096"),
        (
            {"camera": {"position_mm": [0, 1]}},
            r"\[camera\] position_mm must be a list of 3 numbers",
        ),
        ({"cup": 3}, r"cup must be a table \(\[cup\]\), got 3"),
        ({"contact": {"mu_kinetic": 1.2}}, r"\[contact\] mu_kinetic must be <= mu_static \(0\.9\)"),
        ({"camera": {"fps": 7}}, r"\[camera\] fps must be > 0 and divide physics_rate_hz"),
        ({"geometry_rate_hz": 7}, r"geometry_rate_hz must be > 0 and divide physics_rate_hz"),
        ({"skin": {"rate_hz": 0}}, r"\[skin\] rate_hz must be above 0"),
        (
            {"cup": {"grasp_height_mm": 95}},
            r"\[cup\] grasp_height_mm must be < height_mm \(90\.0\), got 95\.0",
        ),
        (
            {"pump": {"nominal_flow_ml_s": 30}},
            r"\[pump\] nominal_flow_ml_s must be <= max_flow_ml_s \(15\.0\)",
        ),
        ({"liquid": {"opacity": 1.5}}, r"\[liquid\] opacity must be from 0 to 1"),
        (
            {"camera": {"jpeg_quality_min": 99, "jpeg_quality_max": 80}},
            r"\[camera\] jpeg_quality_min must be <= jpeg_quality_max",
        ),
        (
            {"gripper": {"nominal_force_n": 50}},
            r"\[gripper\] nominal_force_n must be <= max_force_n",
        ),
    ],
)
def test_bad_values_name_the_key(data: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        SimConfig.from_dict(data)
    assert str(info.value).startswith("sim config: ") and "\n" not in str(info.value)


def test_a_rig_configs_sim_table_is_named_in_messages() -> None:
    with pytest.raises(ConfigError, match=r"^rig\.toml: \[sim\.cup\] mass_g must be above 0"):
        SimConfig.from_dict({"cup": {"mass_g": 0}}, source="rig.toml", table="sim")


def test_toml_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[cup]\nheight_mm = \n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        SimConfig.from_toml(bad)
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[cup]\nvolume = 3\n")
    with pytest.raises(ConfigError, match=r"unknown\.toml: \[cup\] unknown key 'volume'"):
        SimConfig.from_toml(unknown)
    with pytest.raises(ConfigError, match="no such sim config file"):
        SimConfig.from_toml(tmp_path / "missing.toml")


# -- docs/simulation.md's parameter tables say what the code does ------------------------------


def _split_top(cell: str) -> list[str]:
    """``"(1, 2), 0.5"`` -> ``["(1, 2)", "0.5"]``: commas outside brackets separate values."""
    out, depth, current = [], 0, ""
    for ch in cell:
        depth += 1 if ch in "([" else -1 if ch in ")]" else 0
        if ch == "," and depth == 0:
            out.append(current.strip())
            current = ""
        else:
            current += ch
    return [*out, current.strip()]


def _documented(text: str) -> dict[str, str]:
    """``{dotted key: default cell}`` of every ``| parameter | default | unit | source |`` row;
    a row names a section's first key in full (``cup.mass_g``) and the rest by name."""
    lines = [line.strip() for line in text.splitlines()]
    out: dict[str, str] = {}
    for i, line in enumerate(lines):
        if not line.startswith("| parameter | default | unit | source |"):
            continue
        for row in lines[i + 2 :]:
            if not row.startswith("|"):
                break
            name_cell, default_cell = (c.strip() for c in row.strip("|").split("|")[:2])
            names = re.findall(r"`([^`]+)`", name_cell)
            if not names:
                continue  # a derived quantity (e.g. the wall thickness)
            section = names[0].split(".")[0] if "." in names[0] else ""
            keys = [n if "." in n or not section else f"{section}.{n}" for n in names]
            values = _split_top(default_cell)
            assert len(values) == len(keys), f"docs/simulation.md: {row}"
            out.update(zip(keys, values, strict=True))
    return out


def _doc_value(cell: str) -> Any:
    cell = cell.strip()
    if cell.startswith("("):
        return tuple(float(v) for v in cell.strip("()").split(","))
    if cell in ("true", "false"):
        return cell == "true"
    if cell == '"off"':
        return None  # a setting's none_word: the injected faults are off by default
    if cell.startswith('"'):
        return cell.strip('"')
    return float(cell)


def _defaults(obj: Any, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for fld in dataclasses.fields(obj):
        value = getattr(obj, fld.name)
        if dataclasses.is_dataclass(value):
            out |= _defaults(value, f"{prefix}{fld.name}.")
        else:
            out[prefix + fld.name] = value
    return out


def test_the_simulation_docs_tables_give_every_default_the_code_has() -> None:
    documented = _documented(SIMULATION_MD.read_text(encoding="utf-8"))
    defaults = _defaults(SimConfig())
    assert sorted(documented) == sorted(defaults)  # every key in a table, no stale key
    wrong = {}
    for key, cell in documented.items():
        doc, code = _doc_value(cell), defaults[key]
        same = doc == code if isinstance(code, bool | str) else doc == pytest.approx(code)
        if not same:
            wrong[key] = (cell, code)
    assert wrong == {}, "docs/simulation.md differs from SimConfig (doc, code): " + repr(wrong)


def test_a_drifted_simulation_docs_table_is_caught() -> None:
    text = SIMULATION_MD.read_text(encoding="utf-8")
    drifted = text.replace("| `cup.mass_g` | 10 |", "| `cup.mass_g` | 12 |")
    assert drifted != text
    assert _documented(drifted)["cup.mass_g"] == "12" != _documented(text)["cup.mass_g"]
