#!/usr/bin/env bash
# The test suite on a fresh machine (the README's test command; .ci/run calls it): installs what
# the suite needs and is missing, then runs it. Installed from Debian when absent: chromium (the
# evidence report's headless-browser test), slurm-wlm and munge (the campaign test on a
# single-node Slurm cluster, tests/slurm.rs), python3 with venv (the recording's Python reader
# test, tests/oct_images.rs, whose mcap, zstandard and pillow come from PyPI into target/python).
# A failed install is not hidden: the tests that need the package then fail and say why.
set -euo pipefail
cd "$(dirname "$0")/.."
missing=()
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
command -v slurmctld >/dev/null 2>&1 || missing+=(slurm-wlm)
command -v munged >/dev/null 2>&1 || missing+=(munge)
command -v python3 >/dev/null 2>&1 || missing+=(python3)
python3 -c 'import ensurepip' >/dev/null 2>&1 || missing+=(python3-venv)
if ((${#missing[@]})); then
    (apt-get update -qq && apt-get install -y -qq "${missing[@]}" >/dev/null) || echo "warning: could not install ${missing[*]}" >&2
fi
if ! target/python/bin/python3 -c 'import mcap, zstandard, PIL' >/dev/null 2>&1; then
    (python3 -m venv target/python && target/python/bin/pip install -q mcap zstandard pillow) || echo "warning: could not set up target/python" >&2
fi
export SUBRETINAL_PYTHON="$PWD/target/python/bin/python3"
# candle (the learned detector) re-reads /proc/cpuinfo per matrix product when this is unset.
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-$(nproc)}"
cargo test --workspace --release
