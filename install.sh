#!/usr/bin/env bash
# Install diffcontrol into ./.venv.
#   ./install.sh           the package (CPU build of torch 2.13.0)
#   ./install.sh --test    plus the test tools and Debian's chromium for the browser tests
# A user with a GPU can instead run `pip install -e .` in an environment that already has a
# CUDA build of torch; nothing here is CPU-only code.
set -euo pipefail
cd "$(dirname "$0")"
with_test=0
for arg in "$@"; do
  case "$arg" in
    --test) with_test=1 ;;
    -h|--help) sed -n '2,7p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option '$arg' (try --help)" >&2; exit 2 ;;
  esac
done
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
# Pinned first so that the package's `torch>=2.2` is already satisfied and pip does not
# resolve a multi-GB CUDA wheel on a CPU-only machine.
python -m pip install --quiet "torch==2.13.0"
if [ "$with_test" = 1 ]; then
  python -m pip install --quiet -e ".[test]"
  if ! command -v chromium >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ]; then
      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
    else
      echo "install.sh: chromium not found; browser tests will be skipped (apt-get install chromium)" >&2
    fi
  fi
else
  python -m pip install --quiet -e .
fi
echo "installed into $(pwd)/.venv"
