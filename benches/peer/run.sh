#!/usr/bin/env bash
# Peer benchmark (SPEC §12: needle localization on one 128 × 512 × 1024 volume ≤ 30 ms on
# 2 cores and ≥ 20× faster than the OpenCV/Open3D chain): the Rust `perception::localize` and
# benches/peer/localize_peer.py on the SAME volume files, in one run, with per-stage times,
# totals, the ratio and both accuracies against the sidecar ground truth.
#
#   benches/peer/run.sh [N volumes, default 8] [RUNS per volume, default 3]
#
# Environment: PEER_SOURCE=auto|sim-volume|example|randomized (default auto; randomized: the first
# N undistorted needle volumes of `sim-volume --randomized`, each with its own needle model), PEER_THREADS (default 2: the
# SPEC's 2-core target; RAYON_NUM_THREADS / OMP_NUM_THREADS are set from it), PEER_DIR (default
# target/peer-volumes).
#
# Volumes: `subretinal sim-volume` when it works and writes undistorted volumes (the Python
# chain has no Eq. 4.1 correction, so distorted volumes would measure that, not the chain);
# otherwise examples/write_volumes.rs (root package: perception must not depend on devices),
# which renders N varied 30G poses without distortion.
#
# The Python environment (target/peer-venv) is created here on first use: numpy ≥ 2 (opencv 5.x
# needs it), opencv-python-headless, open3d-cpu (needs Debian's libusb-1.0-0 and the pip
# packages dash and plotly to import), nibabel, scipy.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
n="${1:-8}"
runs="${2:-3}"
threads="${PEER_THREADS:-2}"
dir="${PEER_DIR:-$root/target/peer-volumes}"
venv="$root/target/peer-venv"
export RAYON_NUM_THREADS="$threads" OMP_NUM_THREADS="$threads" OPENBLAS_NUM_THREADS="$threads"

# --- Python environment ---------------------------------------------------------------------
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "installing libusb-1.0-0 (open3d needs it)" >&2
    apt-get install -y libusb-1.0-0 >&2 || { apt-get update >&2 && apt-get install -y libusb-1.0-0 >&2; }
fi
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
if ! "$venv/bin/python" -c 'import cv2, open3d, nibabel, numpy, scipy' 2>/dev/null; then
    "$venv/bin/pip" install --quiet "numpy>=2" opencv-python-headless open3d-cpu dash plotly nibabel scipy >&2
fi

# --- Volumes --------------------------------------------------------------------------------
cargo build --release --quiet --example write_volumes
source="${PEER_SOURCE:-auto}"
rm -rf "$dir" && mkdir -p "$dir"
if [ "$source" = randomized ]; then
    cargo build --release --quiet
    i=0; kept=0
    while [ "$kept" -lt "$n" ] && [ "$i" -lt $((20 * n + 20)) ]; do
        f="$(printf '%s/vol_%03d.nii' "$dir" "$kept")"
        if target/release/subretinal sim-volume --randomized "$i" --seed 1 --out "$f" | grep -q '(.*Needle)' \
            && "$venv/bin/python" -c 'import json,sys; d=json.load(open(sys.argv[1])); sys.exit(d["distortion"] is not None or not (d.get("ground_truth") or {}).get("needle_visible"))' "${f%.nii}.json"; then
            kept=$((kept + 1))
        else
            rm -f "${f%.nii}".*
        fi
        i=$((i + 1))
    done
fi
if [ "$source" != example ] && [ "$source" != randomized ]; then
    if cargo run --release --quiet -- sim-volume --needle 30g --resolution full --seed 1 --out "$dir/vol_000.nii" >/dev/null 2>"$dir/sim-volume.err" \
        && "$venv/bin/python" -c 'import json,sys; sys.exit(json.load(open(sys.argv[1]))["distortion"] is not None)' "$dir/vol_000.json"; then
        for i in $(seq 1 $((n - 1))); do
            cargo run --release --quiet -- sim-volume --needle 30g --resolution full --seed $((i + 1)) --out "$(printf '%s/vol_%03d.nii' "$dir" "$i")" >/dev/null
        done
        source=sim-volume
    elif [ "$source" = sim-volume ]; then
        echo "sim-volume failed or wrote distorted volumes:" >&2; cat "$dir/sim-volume.err" >&2; exit 1
    else
        echo "sim-volume not usable here ($(head -c 200 "$dir/sim-volume.err" | tr '\n' ' ')); using examples/write_volumes.rs" >&2
        rm -f "$dir"/vol_000.*
        source=example
    fi
fi
if [ "$source" = example ]; then
    target/release/examples/write_volumes write "$dir" "$n" 30g full
fi
rm -f "$dir/sim-volume.err"

# --- Both chains on the same files ----------------------------------------------------------
size="512×128×1024"; [ "$source" = randomized ] && size="512×(64–128)×1024"
echo "== machine: $(nproc) cores visible, threads $threads, load $(cut -d' ' -f1-3 /proc/loadavg); $(date -u +%FT%TZ); volumes: $source, $n × full $size"
rust_out="$(target/release/examples/write_volumes localize "$dir" "$runs" 30g)"
echo "$rust_out" | grep -v '^RESULT'
py_out="$("$venv/bin/python" benches/peer/localize_peer.py "$dir" "$runs" 0.31)"
echo "$py_out" | grep -v '^RESULT'
"$venv/bin/python" - "$(echo "$rust_out" | sed -n 's/^RESULT //p')" "$(echo "$py_out" | sed -n 's/^RESULT //p')" <<'EOF'
import json, sys
rust, py = json.loads(sys.argv[1]), json.loads(sys.argv[2])
r, p = rust["stages_ms"]["total"], py["stages_ms"]["total"]
print(f"== total per volume (median): Rust {r:.1f} ms, Python/OpenCV/Open3D {p:.1f} ms, ratio {p / r:.1f}x"
      f" (SPEC §12: Rust <= 30 ms, ratio >= 20x)")
print(f"== accuracy vs ground truth: Rust tip {rust['tip_mean_um']:.2f}/{rust['tip_max_um']:.2f} um (mean/max), "
      f"depth {rust['depth_mean_um']:.2f}/{rust['depth_max_um']:.2f} um, rejected {rust['rejected']}; "
      f"Python tip {py['tip_mean_um']:.2f}/{py['tip_max_um']:.2f} um, depth {py['depth_mean_um']:.2f}/{py['depth_max_um']:.2f} um, "
      f"not found {py['rejected']}")
EOF
