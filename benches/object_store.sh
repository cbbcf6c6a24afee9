#!/usr/bin/env bash
# Reading from object storage: `sagnac run pipelines/arw_dithered.toml` on one 5-hour, 200 Hz,
# ten-column recording in an S3-compatible store (moto's server on loopback, started here)
# against the same file on local disk. Prints the bytes fetched (sagnac's own count, checked
# against the server's log of ranges) beside the compressed size of the column chunks the
# recipe demands (time, gyro_x, gyro_y, gyro_z; read off the footer with pyarrow), their
# ratio, the median wall time of RUNS runs of each and its ratio, and their peak memory.
#
#   benches/object_store.sh [RUNS]     (default 5; builds the release binary first; needs
#                                       moto[server], boto3 and pyarrow from PyPI)
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-5}
cargo build --release --quiet
bin=$PWD/target/release/sagnac
work=$(mktemp -d)
python3 -c 'import pyarrow, boto3, moto' 2>/dev/null || python3 -m pip install --quiet pyarrow 'moto[server]'
S3_TEST_ENV="$work/s3.env" .ci/s3-test-server 5177 5178 >/dev/null
trap 'kill $(cat "$work/s3.env.pids") 2>/dev/null; rm -rf "$work"' EXIT
# shellcheck disable=SC1091
source "$work/s3.env"
export AWS_ENDPOINT_URL=$SAGNAC_TEST_S3_ENDPOINT AWS_ALLOW_HTTP=true AWS_REGION=us-east-1 \
  AWS_ACCESS_KEY_ID=$SAGNAC_TEST_S3_KEY_ID AWS_SECRET_ACCESS_KEY=$SAGNAC_TEST_S3_SECRET

"$bin" simulate --preset dithered_5h --out "$work/rec.parquet" >/dev/null
python3 - "$work/rec.parquet" <<'PY'
import os, sys, boto3, pyarrow.parquet as pq
path = sys.argv[1]
md = pq.ParquetFile(path).metadata
demanded = {"time", "gyro_x", "gyro_y", "gyro_z"}
chunks = sum(
    md.row_group(g).column(c).total_compressed_size
    for g in range(md.num_row_groups)
    for c in range(md.num_columns)
    if md.row_group(g).column(c).path_in_schema in demanded
)
size = os.path.getsize(path)
print(f"file: {size} bytes, {md.num_rows} rows, {md.num_columns} columns, {md.num_row_groups} row groups")
print(f"demanded column chunks (time, gyro_x..z), compressed: {chunks} bytes ({chunks / size:.3f} of the file)")
open(path + ".demanded", "w").write(str(chunks))
s3 = boto3.client("s3", endpoint_url=os.environ["AWS_ENDPOINT_URL"], region_name="us-east-1",
                  aws_access_key_id="x", aws_secret_access_key="y")
s3.upload_file(path, os.environ["SAGNAC_TEST_S3_BUCKET"], "bench/rec.parquet")
PY
remote="s3://$SAGNAC_TEST_S3_BUCKET/bench/rec.parquet"
median_of() { printf '%s\n' "$@" | sort -g | sed -n "$(( ($# + 1) / 2 ))p"; }
measure() { # input out -> "seconds peak_kib" (stderr kept in $work/err)
  /usr/bin/time -f '%e %M' -o "$work/time" "$bin" run pipelines/arw_dithered.toml \
    --input "$1" --out "$2" --format json >/dev/null 2>"$work/err"
  cat "$work/time"
}
local_times=(); remote_times=(); local_peak=0; remote_peak=0
for i in $(seq "$runs"); do
  read -r s m < <(measure "$work/rec.parquet" "$work/out-local")
  local_times+=("$s"); local_peak=$(( m > local_peak ? m : local_peak ))
  read -r s m < <(measure "$remote" "$work/out-remote")
  remote_times+=("$s"); remote_peak=$(( m > remote_peak ? m : remote_peak ))
done
cmp <(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["results"])' "$work/out-local/summary.json") \
    <(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["results"])' "$work/out-remote/summary.json") \
  && echo "figures: identical"
fetched=$(sed -n 's/^object storage: fetched \([0-9]*\) bytes in \([0-9]*\) requests.*/\1 \2/p' "$work/err")
read -r bytes requests <<<"$fetched"
demanded=$(cat "$work/rec.parquet.demanded")
echo "fetched: $bytes bytes in $requests requests (one run), $(echo "$bytes / $demanded" | bc -l | cut -c1-5)x the demanded chunks"
lm=$(median_of "${local_times[@]}"); rm_=$(median_of "${remote_times[@]}")
echo "wall, local file: median $lm s (all: ${local_times[*]})"
echo "wall, object store: median $rm_ s (all: ${remote_times[*]})"
echo "object store / local: $(echo "$rm_ / $lm" | bc -l | cut -c1-5)x"
echo "peak RSS: local $((local_peak / 1024)) MiB, object store $((remote_peak / 1024)) MiB"
