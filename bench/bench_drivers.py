"""The hardware rig's capture cost at nominal rates, against the work any capture must do.

Emulated devices run in a child process (a 640 x 480 Motion-JPEG video file as the camera is
read in the rig's process; the tactile skin on a pseudo-terminal at 10 Hz, binary frames; the
Robotiq 2F-85 as a pymodbus RTU server behind a pseudo-terminal pair, polled at 10 Hz), so the
rig's own process holds only the drivers and capture threads. Measured in the same run:

- the rig: CPU seconds of its process (all threads) per second of streaming, at nominal rates;
- baseline: decoding and JPEG-encoding the same number of 640 x 480 frames from the same
  file on one thread, the camera work no capture path can avoid (a USB webcam in MJPG needs
  the same decode);
- the tactile parsers: frames per second of one core, binary and ASCII, against the 10 Hz
  nominal rate.

Prints the rig's share of one core, its ratio to the baseline and to the 10 %-of-a-core budget.
Run: ``.venv/bin/python bench/bench_drivers.py [--seconds 10]`` (about 25 s).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import sys
import tempfile
import time
from multiprocessing.connection import Connection
from multiprocessing.synchronize import Event
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rigs.hardware import HardwareRig  # noqa: E402
from rigs.hardware.config import parse_rig_config  # noqa: E402
from rigs.hardware.emulators import (  # noqa: E402
    PtyDevice,
    Robotiq2F85Emulator,
    Robotiq2F85Model,
    TactileEmulator,
    write_test_video,
)
from rigs.hardware.emulators.serial_devices import default_frame  # noqa: E402
from rigs.hardware.tactile_frames import (  # noqa: E402
    AsciiFrameParser,
    BinaryFrameParser,
    encode_ascii_frame,
    encode_binary_frame,
)
from rigs.rig import TrialSpec  # noqa: E402
from schemas.topics import CAMERA, GRIPPER_STATE, TACTILE  # noqa: E402

BUDGET_CORE_SHARE = 0.10


def _devices(conn: Connection, stop: Event) -> None:
    """Child process: the skin and the gripper, until told to stop."""
    skin_port = PtyDevice()
    skin = TactileEmulator(skin_port, fmt="binary", rate_hz=10.0).start()
    gripper = Robotiq2F85Emulator(Robotiq2F85Model(object_counts=150)).start()
    conn.send((skin_port.path, gripper.port))
    stop.wait()
    skin.stop()
    gripper.stop()
    skin_port.close()


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _rig_cost(video: Path, skin: str, gripper: str, seconds: float) -> tuple[float, dict[str, int]]:
    config = parse_rig_config(
        f"""
[camera]
source = "{video}"
width = 640
height = 480
fps = 30.0
[tactile]
port = "{skin}"
format = "binary"
[gripper]
port = "{gripper}"
poll_hz = 10.0
"""
    )
    counts: dict[str, int] = {}

    def sink(topic: str, *_: object) -> None:
        counts[topic] = counts.get(topic, 0) + 1

    rig = HardwareRig(config)
    rig.subscribe(sink)
    with rig:
        rig.begin_trial(TrialSpec(trial_id="bench"))
        counts.clear()
        cpu0, wall0 = _cpu_s(), time.monotonic()
        rig.wait(seconds)
        cpu1, wall1 = _cpu_s(), time.monotonic()
        rig.end_trial()
    return (cpu1 - cpu0) / (wall1 - wall0), counts


def _baseline_s_per_frame(video: Path, frames: int) -> float:
    cap = cv2.VideoCapture(str(video))
    params = [cv2.IMWRITE_JPEG_QUALITY, 90]
    started = time.process_time()
    done = 0
    while done < frames:
        ok, frame = cap.read()
        if not ok:
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            continue
        cv2.imencode(".jpg", frame, params)
        done += 1
    cap.release()
    return (time.process_time() - started) / frames


def _parser_frames_per_s(binary: bool, frames: int = 20_000) -> float:
    encode = encode_binary_frame if binary else encode_ascii_frame
    stream = b"".join(encode(default_frame(i)) for i in range(200)) * (frames // 200)
    parser = BinaryFrameParser() if binary else AsciiFrameParser()
    started = time.perf_counter()
    got = 0
    for i in range(0, len(stream), 4096):
        got += len(parser.feed(stream[i : i + 4096]))
    elapsed = time.perf_counter() - started
    return got / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="streaming time measured")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        video = write_test_video(Path(tmp) / "cam.avi", frames=60, width=640, height=480, fps=30.0)
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        stop = ctx.Event()
        devices = ctx.Process(target=_devices, args=(child, stop), daemon=True)
        devices.start()
        skin, gripper = parent.recv()
        try:
            share, counts = _rig_cost(video, skin, gripper, args.seconds)
        finally:
            stop.set()
            devices.join(10)
        frames = counts.get(CAMERA, 0)
        baseline = _baseline_s_per_frame(video, max(frames, 30)) * frames / args.seconds

    binary_fps = _parser_frames_per_s(True)
    ascii_fps = _parser_frames_per_s(False)
    rates = {t: counts.get(t, 0) / args.seconds for t in (CAMERA, TACTILE, GRIPPER_STATE)}
    print(
        f"streamed {args.seconds:g} s: camera {rates[CAMERA]:.1f} Hz, tactile "
        f"{rates[TACTILE]:.1f} Hz, gripper {rates[GRIPPER_STATE]:.1f} Hz"
    )
    print(f"rig process CPU          {100 * share:6.2f} % of one core")
    print(f"baseline decode+encode   {100 * baseline:6.2f} % of one core")
    print(f"rig beyond the baseline  {100 * (share - baseline):6.2f} % of one core")
    print(f"rig / baseline           {share / baseline:6.2f}x")
    print(f"rig / budget (10 %)      {share / BUDGET_CORE_SHARE:6.2f}x")
    print(f"binary parser  {binary_fps:10.0f} frames/s = {binary_fps / 10:8.0f}x the 10 Hz stream")
    print(f"ascii parser   {ascii_fps:10.0f} frames/s = {ascii_fps / 10:8.0f}x the 10 Hz stream")


if __name__ == "__main__":
    main()
