#!/usr/bin/env bash
# One-step set-up: creates .venv and installs drpose with its test tools.
#   bash setup.sh            CPU torch wheel unless an NVIDIA GPU is present
#   DRPOSE_TORCH_INDEX=URL   extra index for torch (e.g. https://download.pytorch.org/whl/cpu)
#   DRPOSE_SKIP_APT=1        do not install the OSMesa system library
#   DRPOSE_EXTRAS=dev,tb     extras to install (default dev; tb: TensorBoard)
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
VENV=${DRPOSE_VENV:-.venv}

if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
pip_() { "$VENV/bin/python" -m pip --disable-pip-version-check -q "$@"; }

# OSMesa is the software fallback for machines without EGL; optional, needs root + apt.
if [ "${DRPOSE_SKIP_APT:-0}" != 1 ] && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
    echo "[setup] installing libosmesa6 (OSMesa fallback renderer)"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null) \
      || echo "[setup] warning: libosmesa6 not installed; only the EGL back end will work"
  fi
fi

# torch first: a bare 'torch' requirement would pull a multi-GB CUDA build on CPU machines.
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
  extra=()
  [ -n "${DRPOSE_TORCH_INDEX:-}" ] && extra=(--extra-index-url "$DRPOSE_TORCH_INDEX")
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; then
    echo "[setup] NVIDIA GPU found: installing CUDA torch"
    pip_ install "${extra[@]}" "torch>=2.1"
  else
    echo "[setup] no GPU: installing the CPU torch wheel"
    pip_ install "${extra[@]}" "torch==2.13.0"
  fi
fi

pip_ install -e ".[${DRPOSE_EXTRAS:-dev}]"
# pyrender 0.1.45 pins PyOpenGL==3.1.0: it renders with EGL, but its OSMesa module lacks
# OSMesaCreateContextAttribs, so the OSMesa fallback fails. pip cannot override a dependency's
# pin (declared in pyproject.toml, PyOpenGL>=3.1.7 makes the resolve impossible), so it is
# upgraded here, after the package. `pip check` then reports that one pin and must report
# nothing else (README, "Installation").
pip_ install "PyOpenGL>=3.1.7" 2>&1 | grep -v "pyrender 0.1.45 requires" | grep -v "dependency resolver" || true
"$VENV/bin/python" -c "import OpenGL, sys; v = tuple(int(x) for x in OpenGL.__version__.split('.')[:3]); sys.exit(v < (3, 1, 7))" \
  || { echo "[setup] error: PyOpenGL>=3.1.7 did not install (the OSMesa fallback needs it)" >&2; exit 1; }
broken=$("$VENV/bin/python" -m pip check 2>&1 | grep -v "^pyrender 0.1.45 has requirement PyOpenGL==3.1.0, but you have" \
         | grep -v "^No broken requirements found" || true)
if [ -n "$broken" ]; then
  echo "[setup] error: pip check: $broken" >&2
  exit 1
fi
"$VENV/bin/python" -c "import torch, pyrender, h5py, pymeshlab; print('[setup] ok: torch', torch.__version__)"
