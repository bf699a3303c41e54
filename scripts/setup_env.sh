#!/usr/bin/env bash
# Creates or updates .venv/ from the project's own files (pyproject.toml + requirements-lock.txt).
# Idempotent: a stamp records the hash of those files, so a second call costs nothing.
# The first build takes ~15 min on 2 CPU cores; every step prints a line, pip's progress is shown per package.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=.venv
PY=${PYTHON:-$(command -v python3.11 || command -v python3)}
APT_PKGS="libosmesa6 libegl1 libgl1 libegl-mesa0"

# Offscreen rendering for MuJoCo (EGL/OSMesa) needs these system libraries; install them only when
# missing and when we may (root with apt), otherwise say what is missing and carry on.
missing=""
for p in $APT_PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "setup: installing system packages:$missing"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
  else
    echo "setup: WARNING missing system packages for offscreen rendering:$missing (run as root: apt-get install$missing)"
  fi
fi

want=$(cat pyproject.toml requirements-lock.txt | sha256sum | cut -d' ' -f1)
if [ -f "$VENV/.ervla-stamp" ] && [ "$(cat "$VENV/.ervla-stamp")" = "$want" ]; then
  exit 0
fi
start=$SECONDS
# pip's own lines, one per package, prefixed, as they come (the rest of its chatter is dropped)
progress() { grep --line-buffered -E "^(Collecting|Downloading|Installing|Successfully|ERROR)" | cut -c1-120 | sed -u 's/^/setup:   /' || true; }
if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV with $PY (first build: ~15 min on 2 cores)"
  "$PY" -m venv "$VENV"
else
  echo "setup: pyproject.toml or requirements-lock.txt changed; updating $VENV"
fi
echo "setup: [1/3] upgrading pip"
"$VENV/bin/python" -m pip install --progress-bar off --upgrade "pip>=24" 2>&1 | progress
# The lock pins torch==2.13.0 (a CPU build on this machine's disk); the library itself only asks torch>=2.10.
# PIP_CONSTRAINT (unlike -c) also reaches build-isolation environments, so no sdist build can pull a CUDA
# torch; DS_BUILD_OPS=0 installs DeepSpeed without compiling its CUDA ops (CPU ops JIT-compile on first use).
echo "setup: [2/3] installing ervla[sim,dev,dist] with the pinned versions (the slow step)"
PIP_CONSTRAINT="$PWD/requirements-lock.txt" DS_BUILD_OPS=0 \
  "$VENV/bin/python" -m pip install --progress-bar off -e ".[sim,dev,dist]" 2>&1 | progress
# pip's output is filtered above, so prove the install by importing what the suite needs.
echo "setup: [3/3] checking the environment"
check="import ervla, torch, transformers, peft, mujoco, ray, accelerate, deepspeed"
if ! "$VENV/bin/python" -c "$check" >/dev/null 2>&1; then
  echo "setup: the environment is incomplete:"; "$VENV/bin/python" -c "$check"; exit 1
fi
echo "$want" > "$VENV/.ervla-stamp"
echo "setup: .venv ready ($((SECONDS - start)) s)"
