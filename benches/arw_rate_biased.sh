#!/usr/bin/env bash
# End-to-end timing of `sagnac run pipelines/arw_rate_biased.toml` on a 5-hour, 200 Hz
# simulated Parquet recording (process start, planning, reading, every stage, result files and
# plots included), median of RUNS runs, beside the median time of its `read` stage (decoding the
# recipe's columns from that file). The in-process comparison with merely reading the same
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
reads=()
for i in $(seq "$runs"); do
  start=$(date +%s.%N)
  "$bin" run pipelines/arw_rate_biased.toml --input "$work/rb5h.parquet" --out "$work/out" --timings \
    >/dev/null 2>"$work/timings"
  end=$(date +%s.%N)
  times+=("$(echo "$end - $start" | bc -l)")
  # The `read` stage's own time: decoding just the columns the recipe uses, in parallel.
  reads+=("$(awk '$1 == "read" { print $2 }' "$work/timings")")
done
median_of() { printf '%s\n' "$@" | sort -g | sed -n "$(( ($# + 1) / 2 ))p"; }
median=$(median_of "${times[@]}")
read_median=$(median_of "${reads[@]}")
echo "sagnac run pipelines/arw_rate_biased.toml, 5 h at 200 Hz: median ${median} s over ${runs} runs"
echo "all runs (s): $(printf '%s\n' "${times[@]}" | sort -g | tr '\n' ' ')"
echo "of which reading the recipe's columns (the read stage): median ${read_median} s, ratio $(echo "$median / $read_median" | bc -l | cut -c1-5)"
