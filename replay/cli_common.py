"""What ``vt-replay`` and ``vt-fill`` share: JSON outputs, number formats, the stop-rule option,
and options generated from a config dataclass and checked against its fields' metadata."""

from __future__ import annotations

import argparse
import json
import math
import os
import types
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Final, cast

from recorder.view_server import RERUN_VIEWER, Server, is_rerun_url
from replay.controllers import MAX_CONFIRM_STEPS, MAX_LEAD_S
from replay.controllers import STOP_RULES as STOP_RULES
from schemas.cli import add_options, shown_option_name
from schemas.errors import ConfigError, OutputExistsError
from schemas.settings import Setting, check_limits, settings_of
from training.runtime_names import PRIORITIES, RUNTIME_CHOICES, RUNTIMES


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


def fmt(value: float | None, unit: str = "", digits: int = 1) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}{unit}"


STOP_RULE_HELP = (
    "pump law: 'estimate' stops when the estimate reaches the target (the paper), 'interval' "
    "when the lower end of the checkpoint's interval does"
)


# The options both commands have, as ``setting`` keywords: ``setting(default, **MODEL_OPTION)``.
MODEL_OPTION: Final[dict[str, Any]] = {"metavar": "CKPT", "help": "vt-train model.ckpt"}
"""``--model CKPT``: the vt-train checkpoint the command runs."""
TARGET_OPTION: Final[dict[str, Any]] = {"option": "--target", "metavar": "ML", "unit": "ml"}
"""``--target-ml ML``: the volume the pump stops at, ml (add the help); its one rule is
:func:`recorder.pour.check_fill_target`."""
STOP_RULE_OPTION: Final[dict[str, Any]] = {"choices": STOP_RULES, "help": STOP_RULE_HELP}
"""``--stop-rule``: one of :data:`replay.controllers.STOP_RULES`."""
STOP_LEAD_OPTION: Final[dict[str, Any]] = {
    "metavar": "S",
    "unit": "s",
    "low": 0.0,
    "high": MAX_LEAD_S,
    "help": "stop the pump this many seconds of the commanded flow early: the pump chain's dead "
    "time (off latency, spin-down, fall from the nozzle, half a tactile period; docs/replay.md); "
    "0 is the paper's law",
}
"""``--stop-lead-s S``: the pump law's lead (:class:`replay.controllers.PumpController`)."""
STOP_CONFIRM_OPTION: Final[dict[str, Any]] = {
    "metavar": "N",
    "low": 1,
    "high": MAX_CONFIRM_STEPS,
    "help": "stop the pump only once the law has said off on N consecutive tactile steps "
    "(a noisy estimate's first crossing is its high reading; docs/replay.md); 1 is the paper's law",
}
"""``--stop-confirm N``: consecutive "off" steps before the pump stops."""
JSON_OPTION: Final[dict[str, Any]] = {
    "metavar": "SUMMARY.json",
    "help": "write the summary as JSON",
}
"""``--json SUMMARY.json``: the summary, written to a file that must not exist."""
THREADS_OPTION: Final[dict[str, Any]] = {
    "metavar": "N",
    "low": 1,
    "help": "torch threads (default: torch's)",
}
"""``--threads N``: torch intra-op threads (None: torch's choice)."""
RUNTIME_OPTION: Final[dict[str, Any]] = {
    "choices": RUNTIME_CHOICES,
    "help": "inference runtime: auto (the fastest runtime measured for the checkpoint: int8 for "
    "an image model whose checkpoint carries calibration images, on a CPU; else jit-bf16 for a "
    "bf16-evaluated image model on a CPU with bf16 instructions, else its own precision), "
    + ", ".join(RUNTIMES),
}
"""``--runtime``: how the estimator's forward pass runs (:mod:`training.runtimes`)."""
PRIORITY_OPTION: Final[dict[str, Any]] = {
    "choices": PRIORITIES,
    "help": "scheduling of each estimate: normal, or fifo (SCHED_FIFO for the estimate's "
    "duration, with --threads 1: the p99 stays inside the tactile period on a busy CPU; needs "
    "CAP_SYS_NICE)",
}
"""``--priority``: :data:`training.runtime_names.PRIORITIES`."""
MIN_LATENCY_OPTION: Final[dict[str, Any]] = {
    "option": "--min-latency",  # --min-latency-s: schemas.cli.RENAMED
    "metavar": "S",
    "unit": "s",
    "low": 0.0,
    "high": 10.0,
    "help": "every estimate takes at least S seconds (a slower computer's latency)",
}
"""``--min-latency-s S``: the estimator waits until each estimate has taken ``S`` s."""


def serve_until_interrupted(server: Server) -> None:
    """Say where the gRPC server and the web viewer are and keep the process (and so the
    server) alive until Ctrl-C, which ends it normally (exit 0): serving is what was asked.
    The web viewer is stopped then."""
    import time

    print(f"serving {server.grpc_url}, web viewer {server.web_url}; Ctrl-C to stop", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


def check_interval(rule: str, estimator: Any) -> None:
    """Refuse the interval rule for a checkpoint without an interval (one line)."""
    from replay.controllers import require_interval

    require_interval(rule, model_id=estimator.model_id, interval_ml=estimator.interval_ml)


# -- options generated from a config dataclass ---------------------------------------------------


def add_config_options(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    exclusive: Sequence[str] = (),
    by_hand: Mapping[str, Callable[[argparse.ArgumentParser], None]] | None = None,
) -> None:
    """The options of every field of ``cls``, in field order (:func:`schemas.cli.add_options`).

    ``exclusive``: fields whose options form one mutually exclusive group (placed where the
    first of them is). ``by_hand``: fields whose options a function adds instead (e.g. a pair of
    flags for one field, which no setting describes). An option left out parses to None when
    its field's type admits None, whatever the field's default: that default is the value a
    later step puts in (``vt-fill --resume`` takes the batch's value instead), and the help
    shows it."""
    fields = [s for s in settings_of(cls) if s.limits.cli]
    names = [s.name for s in fields]
    group = None
    for s in fields:
        if by_hand and s.name in by_hand:
            by_hand[s.name](parser)
            continue
        target = parser
        if s.name in exclusive:
            if group is None:
                group = parser.add_mutually_exclusive_group()
            # add_options only calls add_argument, which a group has too
            target = cast(argparse.ArgumentParser, group)
        add_options(target, cls, skip=[n for n in names if n != s.name])
    parser.set_defaults(**{s.name: None for s in fields if _admits_none(s.kind)})


def _admits_none(kind: Any) -> bool:
    return typing.get_origin(kind) in (typing.Union, types.UnionType) and type(None) in (
        typing.get_args(kind)
    )


def check_config(cfg: Any) -> None:
    """Every field of the config dataclass ``cfg`` that is set (not None) against its metadata:
    finite numbers, the range, the choices. The error names the option, the value and what it
    accepts (the field's ``expect``, else the range and its unit)."""
    for s in settings_of(type(cfg)):
        value = getattr(cfg, s.name)
        problem = _problem(s, value) if value is not None else ""
        if problem:
            shown = f"{value:g}" if isinstance(value, float) else str(value)
            raise ConfigError(f"{shown_option_name(s)} {shown}: {problem}")


def _problem(s: Setting, value: Any) -> str:
    lim = s.limits
    infinite = isinstance(value, float) and not math.isfinite(value)
    bad = check_limits(s, value)
    if not (bad or infinite):
        return ""
    if lim.expect:
        return f"must be {lim.expect}"
    if lim.choices is not None:
        return bad
    words = ("a finite number" if infinite else "", lim.range_phrase(), lim.unit)
    return "must be " + " ".join(w for w in words if w)


def check_view_target(rerun: str | None, *, spawn: bool, serve: bool) -> None:
    """At most one of ``--rerun``, ``--spawn``, ``--serve``; ``--rerun`` alone (a viewer), a
    rerun+http:// URL, or an .rrd path that does not exist."""
    if sum((rerun is not None, spawn, serve)) > 1:
        raise ConfigError("give at most one of --rerun, --spawn, --serve")
    if rerun is None or rerun == RERUN_VIEWER or is_rerun_url(rerun):
        return
    if Path(rerun).suffix != ".rrd":
        raise ConfigError(
            f"--rerun {rerun}: the recording file must end in .rrd (or give a rerun+http:// URL, "
            "or no value for a viewer)"
        )
    if Path(rerun).exists():
        raise OutputExistsError(rerun, "pass another --rerun path")


def rerun_file(rerun: str | None) -> Path | None:
    """The .rrd a checked ``--rerun`` value names; None for a viewer, a URL or no view."""
    if rerun is None or rerun == RERUN_VIEWER or is_rerun_url(rerun):
        return None
    return Path(rerun)


def view_target_fields(rerun: str | None, *, spawn: bool, serve: bool) -> dict[str, Any]:
    """``replay.views.ViewTarget``'s ``rrd``, ``url``, ``spawn`` and ``serve`` for checked
    ``--rerun``, ``--spawn`` and ``--serve`` values (``--rerun`` alone is ``--spawn``)."""
    return {
        "rrd": rerun_file(rerun),
        "url": rerun if rerun is not None and is_rerun_url(rerun) else None,
        "spawn": spawn or rerun == RERUN_VIEWER,
        "serve": serve,
    }


FILL_STOP_WORDS: Final = {
    "open_loop": "open loop",
    "controller": "controller",
    "safety": "safety stop",
    "volume_limit": "safety limit",
    "time_limit": "time limit",
}
"""How the summaries name each way a fill ended (``recorder.protocol.ProtocolResult.fill_stop``)."""


EARLY_STOPS: Final = ("safety", "volume_limit", "time_limit")
"""Fill endings that are not the controller reaching the target: the pump was stopped because
something was wrong (vt-fill exits 1 and says why for each)."""


def fill_stop_words(fill_stop: str) -> str:
    """``fill_stop`` as the summaries say it; an unknown one with spaces for underscores."""
    return FILL_STOP_WORDS.get(fill_stop, fill_stop.replace("_", " "))


def skin_line(estimator: Any, skins: Iterable[str]) -> str:
    """One line when some of ``skins`` (a log's or a dataset's ``sensor_id``) are not among the
    skins the estimator's model was trained on; "" otherwise (docs/replay.md, "You replaced the
    skin")."""
    new = estimator.unfamiliar_skins(list(skins))
    if not new:
        return ""
    known = ", ".join(estimator.skins)
    return (
        f"skin {', '.join(new)} is not among the skins {estimator.model_id} was trained on "
        f"({known}): expect its estimates to be flagged as novel; adapt the model with "
        "vt-train --finetune"
    )
