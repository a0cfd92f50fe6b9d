#!/usr/bin/env python3
"""Markdown rows from scaling.sh output: table.py scaling.jsonl"""
import json
import sys

print("| run | queries computed | s/frame (median wall) | CPU s/frame | GFLOP/frame | peak RSS MiB | allocations/frame | load avg |")
print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
for line in open(sys.argv[1]):
    r = json.loads(line)
    b = r["bench"]
    allocs = b.get("heap_allocations_per_frame", [])
    a = "/".join(str(x) for x in allocs) if allocs else "n/a"
    print(
        f"| {r['run']} | {b['active_queries']} | {b['median_frame_seconds']:.2f} | "
        f"{b['median_frame_cpu_seconds']:.2f} | {b['gflop_per_frame']:.0f} | "
        f"{b['peak_rss_mib']:.0f} | {a} | {r['load']} |"
    )
