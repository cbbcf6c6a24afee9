#!/usr/bin/env bash
# End-to-end timing and peak memory of `sagnac run pipelines/alignment_experiment.toml` over
# one experiment's 30 simulated 40-min, 200 Hz alignment runs (a fan-in: every file aligned,
# files in parallel, then the spread and the fit once): median wall time over RUNS runs on 1
# and on 2 threads, their ratio, and the peak resident memory of the process with 30 files
# and with 4 (bounded by the files in flight, one per thread, not by the set).
#
#   benches/alignment_experiment.sh [RUNS]     (default 3; builds the release binary first)
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-3}
cargo build --release --quiet
bin=$PWD/target/release/sagnac
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/runs" "$work/four"
for k in $(seq -w 1 30); do
  "$bin" simulate --preset alignment --set seed="$((10#$k))" --set inner_start_deg="$((10#$k * 11))" \
    --set arw_deg_rth='[0.0005, 0.0005, 0.0005]' --out "$work/runs/run$k.parquet" >/dev/null
done
cp "$work"/runs/run0[1-4].parquet "$work/four/"
median_of() { printf '%s\n' "$@" | sort -g | sed -n "$(( ($# + 1) / 2 ))p"; }
measure() { # threads dir -> "seconds peak_kib"
  /usr/bin/time -f '%e %M' -o "$work/time" "$bin" run pipelines/alignment_experiment.toml \
    --input "$2/*.parquet" --set arw=0.0005 --threads "$1" --out "$work/out" --format json >/dev/null
  cat "$work/time"
}
declare -A med peak
for threads in 1 2; do
  times=(); mems=()
  for i in $(seq "$runs"); do
    read -r s m < <(measure "$threads" "$work/runs")
    times+=("$s"); mems+=("$m")
  done
  med[$threads]=$(median_of "${times[@]}")
  peak[$threads]=$(printf '%s\n' "${mems[@]}" | sort -g | tail -1)
  echo "30 runs, $threads thread(s): median ${med[$threads]} s over $runs runs (all: $(printf '%s ' "${times[@]}")), peak RSS $((peak[$threads] / 1024)) MiB"
done
echo "speed-up on 2 threads: $(echo "${med[1]} / ${med[2]}" | bc -l | cut -c1-5)x"
read -r s m < <(measure 2 "$work/four")
echo "4 runs, 2 threads: ${s} s, peak RSS $((m / 1024)) MiB (30 runs: $((peak[2] / 1024)) MiB)"
