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

# Sort `pip check` output (stdin, with its stderr) into what stops the set-up and what does not.
# Prints "error: <line>" for a broken requirement and "warning: <line>" for pip's own notes
# (e.g. "WARNING: Ignoring invalid distribution ~orch", left by an interrupted install) and for a
# platform-tag complaint, which pip >= 24.1 also gives for wheels it just installed correctly
# (pypa/pip#13709); the one known pin (pyrender's PyOpenGL==3.1.0, README "Installation") and the
# all-clear are dropped.
pip_check_lines() {
  local line
  while IFS= read -r line; do
    case "$line" in
      ""|"No broken requirements found"*) ;;
      "pyrender 0.1.45 has requirement PyOpenGL==3.1.0, but you have"*) ;;
      "WARNING:"*|"DEPRECATION:"*|*" is not supported on this platform"*) echo "warning: $line" ;;
      *) echo "error: $line" ;;
    esac
  done
}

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
# upgraded here, after the package. `pip check` then reports that one pin; any broken
# requirement beside it stops the set-up (README, "Installation"; pip_check_lines above).
pip_ install "PyOpenGL>=3.1.7" 2>&1 | grep -v "pyrender 0.1.45 requires" | grep -v "dependency resolver" || true
"$VENV/bin/python" -c "import OpenGL, re, sys; v = tuple(int(x) for x in re.findall(r'\d+', OpenGL.__version__)[:3]); sys.exit(v < (3, 1, 7))" \
  || { echo "[setup] error: PyOpenGL>=3.1.7 did not install (the OSMesa fallback needs it)" >&2; exit 1; }
# pip check: pyrender's PyOpenGL pin is the one expected line; a broken requirement stops here,
# a platform-tag complaint is only a warning.
checked=$("$VENV/bin/python" -m pip check 2>&1 | pip_check_lines || true)
if [ -n "$checked" ]; then
  echo "$checked" | sed 's/^/[setup] pip check: /' >&2
fi
if echo "$checked" | grep -q "^error: "; then
  echo "[setup] error: pip check reports broken requirements besides pyrender's PyOpenGL pin (above);" \
       "the venv is installed but may not work: fix them, or DRPOSE_VENV=<new folder> bash setup.sh" >&2
  exit 1
fi
"$VENV/bin/python" -c "import torch, pyrender, h5py, pymeshlab; print('[setup] ok: torch', torch.__version__)"
