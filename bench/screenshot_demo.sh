#!/usr/bin/env bash
# Screenshot of the `make demo` trace in Rerun's web viewer, for the README (docs/img/demo_trace.png).
# Needs Debian's chromium (`apt-get install -y chromium`); no GPU: Chromium renders WebGL in
# software (SwiftShader). Python deps for the browser part go into a separate tool venv under
# bench/out/, not into the project's .venv.
#   bash bench/screenshot_demo.sh [OUT.png]     (REUSE=1: keep an existing bench/out/demo trace)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-docs/img/demo_trace.png}
RRD=bench/out/demo/figure_eight.rrd
WEB_PORT=${WEB_PORT:-9290}
GRPC_PORT=${GRPC_PORT:-9291}
TOOLS=bench/out/screenshot-venv

command -v chromium >/dev/null || { echo "needs chromium: apt-get install -y chromium"; exit 1; }
if [[ "${REUSE:-0}" != 1 || ! -f $RRD ]]; then make demo; fi
if [[ ! -x $TOOLS/bin/python ]]; then
  python3 -m venv "$TOOLS"
  "$TOOLS/bin/python" -m pip install --quiet playwright pillow
fi

setsid .venv/bin/rerun --web-viewer --bind 127.0.0.1 --web-viewer-port "$WEB_PORT" --port "$GRPC_PORT" \
  --renderer webgl "$RRD" > bench/out/demo/web_viewer.log 2>&1 &
viewer=$!
# .venv/bin/rerun is a wrapper that starts the real binary: stop the whole process group
trap 'kill -- -$viewer 2>/dev/null || true' EXIT
for _ in $(seq 100); do
  grep -q "Hosting a web-viewer" bench/out/demo/web_viewer.log && break
  kill -0 $viewer 2>/dev/null || { cat bench/out/demo/web_viewer.log; exit 1; }
  sleep 0.2
done
URL="http://127.0.0.1:$WEB_PORT/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A$GRPC_PORT%2Fproxy&renderer=webgl"
mkdir -p "$(dirname "$OUT")"
"$TOOLS/bin/python" bench/screenshot_demo.py "$URL" "$OUT" --wait "${WAIT:-30}"
ls -l "$OUT"
