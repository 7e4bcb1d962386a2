#!/usr/bin/env bash
# The README's Rerun screenshots: the native viewer under Xvfb, rendering with Mesa's software
# Vulkan (lavapipe), writing one frame once the recording has loaded and quitting. Needs
# Debian's xvfb, xauth and mesa-vulkan-drivers. The default blueprint follows the newest data,
# so the frame shows the whole trial with the time cursor at its end. The window is drawn at
# twice its logical size (3200x2000 pixels); the virtual screen is more than twice as large so
# the pointer, parked at the screen's centre, stays off the window (no hover tooltip).
#   docs/screenshot.sh runs/demo/replay.rrd docs/img/rerun_demo.png
#   .venv/bin/vt-view LOG --rerun view.rrd && docs/screenshot.sh view.rrd docs/img/rerun_view.png
set -euo pipefail
rrd=${1:-runs/demo/replay.rrd}
out=${2:-docs/img/rerun_demo.png}
xvfb-run -a -s "-screen 0 6600x4400x24" \
  .venv/bin/rerun "$rrd" --screenshot-to "$out" --window-size 1600x1000 --renderer vulkan
