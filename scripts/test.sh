#!/usr/bin/env bash
# The test suite on a fresh machine (the README's test command; .ci/run calls it): installs what
# the suite needs and is missing, then runs it. Installed from Debian when absent: chromium (the
# evidence report's headless-browser test), slurm-wlm and munge (the campaign test on a
# single-node Slurm cluster, tests/slurm.rs). A failed install is not hidden: the tests that need
# the package then fail and say why.
set -euo pipefail
cd "$(dirname "$0")/.."
missing=()
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
command -v slurmctld >/dev/null 2>&1 || missing+=(slurm-wlm)
command -v munged >/dev/null 2>&1 || missing+=(munge)
if ((${#missing[@]})); then
    (apt-get update -qq && apt-get install -y -qq "${missing[@]}" >/dev/null) || echo "warning: could not install ${missing[*]}" >&2
fi
cargo test --workspace --release
