"""What ``vt-record`` is asked to do: :class:`RecordConfig`, checked before anything runs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from recorder.pour import check_fill_target
from recorder.view_server import BIND_OPTION, LOOPBACK, check_bind
from recorder.writer import DEFAULT_FLUSH_INTERVAL_S
from rigs.factory import RigKind, check_rig_options
from schemas.errors import ConfigError
from schemas.files import CONFIG_FILE_LIMIT, FileReadError, open_regular
from schemas.metadata import MAX_VOLUME_ML
from schemas.settings import setting

MAX_SETTINGS_FILE_BYTES = CONFIG_FILE_LIMIT
"""``batch.json`` and a rig config are a few hundred bytes; a larger file is not one (the
limit of every settings file, :data:`schemas.files.CONFIG_FILE_LIMIT`)."""

RIG_CONFIG_HELP = "TOML rig config: required for hardware, optional simulator settings for sim"
"""``--config``'s help in vt-record and vt-fill."""


@dataclass(slots=True)
class RecordConfig:
    """What ``vt-record`` was asked to do: one field per option (the options are generated from
    the fields). Options left None take the batch's recorded value on ``--resume`` (or the
    default for a new batch)."""

    out: Path = setting(metavar="DIR")
    """The batch folder; created if missing."""
    rig: RigKind = setting("sim", help="the simulated rig or real devices")
    config_path: Path | None = setting(
        None, option="--config", metavar="RIG.toml", help=RIG_CONFIG_HELP
    )
    """TOML rig config (required for ``hardware``; optional ``[sim]`` settings for ``sim``)."""
    trials: int | None = setting(None, metavar="N")
    """Trials the batch should hold in total (default 1)."""
    seed: int | None = setting(None, metavar="SEED")
    """Batch seed; per-trial seeds derive from it (default 0)."""
    volume_ml: float | None = setting(None, option="--volume", metavar="ML", unit="ml")
    """Static trials: every trial holds this volume (default: the rig draws one per trial).
    Fill trials: the start volume (default 0)."""
    fill_to_ml: float | None = setting(None, option="--fill-to", metavar="ML", unit="ml")
    """Run fill trials to this volume under open-loop pump control."""
    flow_ml_s: float | None = setting(None, option="--flow", metavar="ML_S", unit="ml/s")
    """Pump flow of fill trials (default: the protocol's 5)."""
    grip_force_n: float | None = setting(None, option="--grip-force", metavar="FORCE_N", unit="N")
    """Commanded grip force of every trial, N (default: the rig's nominal force, which the
    simulated rig perturbs per trial). Training data for a closed loop whose grasp controller
    changes the grip should cover the forces it commands."""
    hold_s: float | None = setting(None, option="--hold", metavar="S", unit="s")
    """Hold duration: static trials hold the cup this long, the stable grasp vt-label labels;
    fill trials settle this long after the fill; vt-fill's 2 s suffices for its fills, which
    need no labelled stable part (default 5)."""
    realtime: bool = setting(False)
    """Pace the simulated rig to the wall clock (hardware always runs in real time)."""
    camera: bool | None = setting(
        None,
        option="--no-camera",
        help="simulated rig without a camera, for tactile-only evaluation: no frames are drawn, "
        "encoded or logged; every other stream is that of the rig with a camera",
    )
    """False (``--no-camera``): a camera-free simulated rig, for tactile-only evaluation (no
    frames drawn, encoded or logged). None: the batch's setting on ``--resume``, else what the
    sim config says (a camera by default). Hardware rigs always record their camera."""
    resume: bool = setting(False, help="continue the batch in DIR (never overwrites)")
    flush_interval_s: float = setting(
        DEFAULT_FLUSH_INTERVAL_S,
        option="--flush-interval",
        metavar="S",
        unit="s",
        help="fsync at least this often; the most a crash loses",
    )
    rerun: str | None = setting(None, cli=False)
    """Live view: "spawn" (a viewer), a path ending .rrd, or a rerun+http:// URL; None = off."""
    bind: str = setting(LOOPBACK, **BIND_OPTION)
    """The address the viewer ``--rerun`` spawns listens on (:mod:`recorder.view_server`)."""
    quiet: bool = setting(False, flags=("-q",), help="no progress display")

    def validate(self) -> None:
        if self.rig not in ("sim", "hardware"):
            raise ConfigError(f"--rig must be 'sim' or 'hardware', got {self.rig!r}")
        if self.config_path is not None:
            _check_regular(self.config_path, "--config", "rig config")
        check_rig_options(self.rig, self.config_path, camera=self.camera)
        if self.trials is not None and self.trials < 1:
            raise ConfigError(f"--trials must be at least 1, got {self.trials}")
        if self.seed is not None and not 0 <= self.seed < 2**63:
            raise ConfigError(f"--seed must be a non-negative integer below 2**63, got {self.seed}")
        if self.volume_ml is not None and not 0.0 <= self.volume_ml <= MAX_VOLUME_ML:
            raise ConfigError(
                f"--volume-ml must lie in 0..{MAX_VOLUME_ML:g} ml, got {self.volume_ml:g}"
            )
        if self.fill_to_ml is not None:
            check_fill_target(self.fill_to_ml, start_ml=self.volume_ml or 0.0, what="--fill-to-ml")
        elif self.flow_ml_s is not None:
            raise ConfigError("--flow-ml-s applies to fill trials only (add --fill-to-ml ML)")
        if self.flow_ml_s is not None and self.flow_ml_s <= 0:
            raise ConfigError(f"--flow-ml-s must be positive, got {self.flow_ml_s:g} ml/s")
        if self.grip_force_n is not None and not 0.0 < self.grip_force_n <= 1000.0:
            raise ConfigError(f"--grip-force-n must lie in (0, 1000] N, got {self.grip_force_n:g}")
        if self.hold_s is not None and not 0.0 <= self.hold_s <= 3600.0:
            raise ConfigError(f"--hold-s must lie in 0..3600 s, got {self.hold_s:g}")
        if not 0.001 <= self.flush_interval_s <= 60.0:
            raise ConfigError(
                f"--flush-interval-s must lie in 0.001..60 s, got {self.flush_interval_s:g}"
            )
        check_bind(self.bind)


def _check_regular(path: Path, option: str, what: str) -> None:
    """Refuse a path that is not a regular file (a FIFO, a device, a directory) before any
    reader opens it, and one larger than a settings file can be."""
    try:
        with open_regular(path, what=what) as (_, size):
            if size > MAX_SETTINGS_FILE_BYTES:
                raise ConfigError(
                    f"{option} {path}: {size} bytes, more than a {what} can be "
                    f"({MAX_SETTINGS_FILE_BYTES} bytes)"
                )
    except FileReadError as exc:
        if exc.detail == "no such file":
            raise ConfigError(f"{option} {path}: no such {what} file") from None
        raise ConfigError(f"{option} {exc}") from None
