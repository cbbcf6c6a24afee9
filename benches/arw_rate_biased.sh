#!/usr/bin/env bash
# End-to-end timing of `sagnac run pipelines/arw_rate_biased.toml` on a 5-hour, 200 Hz
# simulated Parquet recording (process start, planning, reading, every stage, result files and
# plots included), median of RUNS runs. The in-process comparison with merely reading the same
# columns is `cargo bench --bench arw_rate_biased` (bare_read vs whole_recipe).
#
#   benches/arw_rate_biased.sh [RUNS]     (default 7; builds the release binary first)
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-7}
cargo build --release --quiet
bin=target/release/sagnac
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$bin" simulate --preset rate_biased --set seed=1 --set accelerometers=false --out "$work/rb5h.parquet" >/dev/null
times=()
for i in $(seq "$runs"); do
  start=$(date +%s.%N)
  "$bin" run pipelines/arw_rate_biased.toml --input "$work/rb5h.parquet" --out "$work/out" >/dev/null
  end=$(date +%s.%N)
  times+=("$(echo "$end - $start" | bc -l)")
done
sorted=$(printf '%s\n' "${times[@]}" | sort -g)
median=$(echo "$sorted" | sed -n "$(( (runs + 1) / 2 ))p")
echo "sagnac run pipelines/arw_rate_biased.toml, 5 h at 200 Hz: median ${median} s over ${runs} runs"
echo "all runs (s): $(echo "$sorted" | tr '\n' ' ')"
