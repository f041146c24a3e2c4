#!/usr/bin/env bash
# Real-time runs of the nominal image scenario, one line per run, unattended.
#   scripts/realtime-runs.sh [SEEDS] [OUT_DIR]
#   SEEDS: a list like "1 2 3" or a range "1-10" (default 1-10); OUT_DIR default out/realtime-runs.
#   SUBRETINAL: the binary (default target/release/subretinal, built if missing).
# Each run is `subretinal run --realtime --scenario nominal_image --seed N --out OUT_DIR/seed-N`
# (about 205 s of wall time). A run passes when it ends `done` with the true final depth within
# safety.depth_tolerance (10 um) of the target. The line gives the 1-minute load average at the
# start of the run, the outcome, the true depth error, p99.9 / max of the control thread's
# wake-up latency, the watchdog heartbeat age and the robot-state age (us) from summary.json, and
# the steal time: how long the hypervisor ran something else on the VM's vCPUs during the run.
set -euo pipefail
cd "$(dirname "$0")/.."
seeds="${1:-1-10}"
out="${2:-out/realtime-runs}"
bin="${SUBRETINAL:-target/release/subretinal}"
if [[ "$seeds" =~ ^([0-9]+)-([0-9]+)$ ]]; then
    seeds="$(seq "${BASH_REMATCH[1]}" "${BASH_REMATCH[2]}")"
fi
[[ -x "$bin" ]] || cargo build --release
mkdir -p "$out"
# Time the hypervisor ran other guests on this VM's vCPUs (steal, summed over CPUs), in ms.
steal_ms() { awk '/^cpu /{print $9 * 1000 / '"$(getconf CLK_TCK)"'}' /proc/stat; }
pass=0
total=0
printf '%-5s %-5s %-8s %-9s %-18s %-18s %-18s %s\n' seed load outcome depth_err "wake p99.9/max" "heartbeat p99.9/max" "state p99.9/max" trips
for seed in $seeds; do
    dir="$out/seed-$seed"
    load="$(cut -d' ' -f1 /proc/loadavg)"
    steal0="$(steal_ms)"
    "$bin" run --realtime --scenario nominal_image --seed "$seed" --out "$dir" >"$dir.log" 2>&1 || true
    total=$((total + 1))
    steal="$(( $(steal_ms) - steal0 ))"
    line="$(python3 - "$dir/summary.json" "$seed" "$load" "$steal" <<'PY'
import json, sys
path, seed, load, steal = sys.argv[1:]
try:
    s = json.load(open(path))
except (OSError, ValueError) as e:
    print(f"{seed:<5} {load:<5} no-summary ({e.__class__.__name__})")
    sys.exit(1)
rt = s.get("realtime") or {}
def pair(key):
    h = rt.get(key) or {}
    return f"{h.get('p999_us', float('nan')):.1f}/{h.get('max_us', float('nan')):.1f}"
true = s.get("true_final_depth_um")
err = None if true is None else true - s["target_depth_um"]
ok = s["outcome"] == "done" and err is not None and abs(err) <= 10.0
trips = ",".join(t["requirement"] for t in s.get("trips", [])) or "-"
err_text = "-" if err is None else f"{err:+.2f}um"
print(f"{seed:<5} {load:<5} {s['outcome']:<8} {err_text:<9} {pair('wake_up'):<18} {pair('heartbeat_age'):<18} {pair('state_age'):<18} {trips} lost_periods={rt.get('lost_periods')} wall={s['wall_s']:.0f}s steal={steal}ms")
sys.exit(0 if ok else 1)
PY
)" && pass=$((pass + 1)) || true
    echo "$line"
done
echo "passed $pass of $total (done, true depth within +-10 um); summaries in $out/seed-N/summary.json"
[[ "$pass" -eq "$total" ]]
