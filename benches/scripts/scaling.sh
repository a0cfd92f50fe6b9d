#!/usr/bin/env bash
# The end-to-end tables of benches/README.md from one run:
#   benches/scripts/scaling.sh [TRACKON_BINARY] [OUT.jsonl]
# Each line of OUT is `{"run": NAME, "load": LOADAVG, ...trackon bench --json}`;
# benches/scripts/table.py turns it into the markdown rows.
set -euo pipefail
bin=${1:-target/release/trackon}
out=${2:-scaling.jsonl}
: >"$out"
run() {
    local name=$1
    shift
    local load
    load=$(cut -d' ' -f1 /proc/loadavg)
    local json
    json=$("$bin" bench --frames 3 --warmup 2 --json "$@")
    printf '{"run": "%s", "load": %s, "bench": %s}\n' "$name" "$load" "$json" >>"$out"
    echo "$name done" >&2
}
run "official" --queries 5 --support-grid 20 --memory-size 48 --threads 2
run "5 user, no grid" --queries 5 --support-grid 0 --memory-size 48 --threads 2
run "100 user, no grid" --queries 100 --support-grid 0 --memory-size 48 --threads 2
run "1000 user, no grid" --queries 1000 --support-grid 0 --memory-size 48 --threads 2
run "K = 12" --queries 5 --support-grid 20 --memory-size 12 --threads 2
run "K = 96" --queries 5 --support-grid 20 --memory-size 96 --threads 2
run "1 thread" --queries 5 --support-grid 20 --memory-size 48 --threads 1
run "f16 storage" --queries 5 --support-grid 20 --memory-size 48 --threads 2 --precision f16
run "official (again)" --queries 5 --support-grid 20 --memory-size 48 --threads 2
