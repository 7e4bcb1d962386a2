"""What ``vt-replay`` and ``vt-fill`` share: JSON outputs, number checks and formats, the
stop-rule option."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from schemas.errors import ConfigError, OutputExistsError


def write_json_new(path: Path, obj: Any) -> None:
    """Write JSON to a file that must not exist (temporary name, then a no-clobber link)."""
    if path.exists():
        raise OutputExistsError(path, "pass another --json path")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=json_default) + "\n")
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise OutputExistsError(path, "pass another --json path") from None
    finally:
        tmp.unlink(missing_ok=True)


def json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def check_finite(value: float | None, name: str, *, low: float = 0.0) -> None:
    if value is not None and (not math.isfinite(value) or value < low):
        raise ConfigError(f"{name} {value}: give a finite number >= {low:g}")


def fmt(value: float | None, unit: str = "", digits: int = 1) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}{unit}"


STOP_RULE_HELP = (
    "pump law: 'estimate' stops when the estimate reaches the target (the paper), 'interval' "
    "when the lower end of the checkpoint's interval does"
)


def check_stop_rule(rule: str) -> None:
    from replay.controllers import STOP_RULES

    if rule not in STOP_RULES:
        raise ConfigError(f"--stop-rule {rule!r}: choose one of {', '.join(STOP_RULES)}")


def check_interval(rule: str, estimator: Any) -> None:
    """Refuse the interval rule for a checkpoint without an interval (one line)."""
    from replay.controllers import require_interval

    require_interval(rule, model_id=estimator.model_id, interval_ml=estimator.interval_ml)
