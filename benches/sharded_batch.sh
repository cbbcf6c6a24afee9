#!/usr/bin/env bash
# Sharded batches as a scheduler runs them: 16 simulated 1-hour, 200 Hz dithered recordings
# through pipelines/arw_dithered.toml, as `--shard K/N` processes of one thread each started
# side by side (N = 1: one process takes all 16 files; N = 2: two processes of 8), then
# `sagnac merge`. Prints per N the median wall time over RUNS repetitions, the time per file
# (wall / 16), the speed-up, and the peak resident memory of each shard process.
#
#   benches/sharded_batch.sh [RUNS]     (default 3; builds the release binary first)
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-3}
cargo build --release --quiet
bin=$PWD/target/release/sagnac
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/rec"
for k in $(seq -w 1 16); do
  "$bin" simulate --preset dithered --set seed="$((10#$k))" --set duration_s=3600 \
    --out "$work/rec/run$k.parquet" >/dev/null
done
median_of() { printf '%s\n' "$@" | sort -g | sed -n "$(( ($# + 1) / 2 ))p"; }
declare -A med
for n in 1 2; do
  walls=(); peaks=()
  for i in $(seq "$runs"); do
    rm -rf "$work/out"
    start=$(date +%s.%N)
    for k in $(seq 0 $((n - 1))); do
      /usr/bin/time -f '%M' -o "$work/mem-$k" "$bin" run pipelines/arw_dithered.toml \
        --input "$work/rec/*.parquet" --shard "$k/$n" --threads 1 --out "$work/out" >/dev/null 2>&1 &
    done
    wait
    "$bin" merge "$work/out" >/dev/null
    end=$(date +%s.%N)
    walls+=("$(echo "$end - $start" | bc -l)")
    for k in $(seq 0 $((n - 1))); do peaks+=("$(cat "$work/mem-$k")"); done
  done
  med[$n]=$(median_of "${walls[@]}")
  peak=$(printf '%s\n' "${peaks[@]}" | sort -g | tail -1)
  printf '%d process(es) side by side: median %.2f s for 16 files (%.3f s per file), peak RSS per process %d MiB\n' \
    "$n" "${med[$n]}" "$(echo "${med[$n]} / 16" | bc -l)" "$((peak / 1024))"
done
echo "speed-up with 2 processes: $(echo "${med[1]} / ${med[2]}" | bc -l | cut -c1-5)x"
