#!/usr/bin/env bash
# trackon and the official Track-On2 Predictor timed alternately on this machine, ROUNDS times, at the
# released configuration (DINOv3 ViT-S/16+ adapter, 384x512, D = 256, memory 24 -> 72, 5 + 400 queries,
# raw frames 640x480, point memory full from frame 1 on, 2 threads, seeded random weights on both sides).
# Prints each round, a stage table where both sides time the same work, and the ratio of the best
# medians (min is the least noisy figure on a shared machine). Modelled on ../shared/reference/side_by_side.sh.
# usage: benches/scripts/side_by_side_trackon2.sh TRACKON_BIN [ROUNDS] [OUT_DIR]
set -euo pipefail
BIN=$1; R=${2:-3}; OUT=${3:-$(mktemp -d)}; mkdir -p "$OUT"
here=$(cd "$(dirname "$0")" && pwd)
ref=$(cd "$here/../../../shared/reference" && pwd)
REF_PY=${REF_PY:-$("$ref/setup.sh")}
THREADS=${THREADS:-2}
for r in $(seq 1 "$R"); do
  "$BIN" bench --method trackon2 --frames 3 --warmup 1 --queries 5 --support-grid 20 --size 640x480 \
    --threads "$THREADS" --json > "$OUT/ours.$r.json"
  "$REF_PY" "$here/time_ref_trackon2.py" --frames 4 --threads "$THREADS" --json "$OUT/torch.$r.json" >/dev/null
done
"$REF_PY" - "$OUT" "$R" <<'PY'
import json, sys
out, R = sys.argv[1], int(sys.argv[2])
ours = [json.load(open(f"{out}/ours.{r}.json")) for r in range(1, R + 1)]
ref = [json.load(open(f"{out}/torch.{r}.json")) for r in range(1, R + 1)]
# trackon bench stages -> the reference's hooks that time the same work (memory_write has no
# counterpart: the reference's memory roll is in its "other").
pairs = [(["backbone"], ["frame_features"], "backbone (ViT-S/16+ adapter, FPN)"),
         (["query_decoder"], ["feature_attention", "query_attention", "memory_attention", "projection1"],
          "query decoder"),
         (["correlation"], ["correlation"], "correlation (both)"),
         (["rerank"], ["rerank", "projection2"], "re-rank"),
         (["offset_head", "visibility"], ["prediction_head"], "prediction head")]
for r, (o, t) in enumerate(zip(ours, ref), 1):
    print(f"round {r}: trackon {o['median_frame_seconds']:.2f} s/frame, pytorch {t['median_seconds_per_frame']:.2f} s/frame"
          f" (load average {o['load_average']})")
print(f"{'stage':<36}{'pytorch s':>10}{'trackon s':>10}{'ratio':>8}")
for ours_names, ref_names, label in pairs:
    bt = min(sum(t["median_stage_seconds"].get(n, 0.0) for n in ref_names) for t in ref)
    bo = min(sum(o["stages"].get(n, float("nan")) for n in ours_names) for o in ours)
    print(f"{label:<36}{bt:>10.3f}{bo:>10.3f}{bt / bo:>7.2f}x")
bo = min(o["median_frame_seconds"] for o in ours); bt = min(t["median_seconds_per_frame"] for t in ref)
rss = max(o["peak_rss_mib"] for o in ours); trss = max(t["rss_mib"]["peak_during_inference"] or 0 for t in ref)
print(f"frame: pytorch {bt:.2f} s, trackon {bo:.2f} s, speed-up {bt / bo:.2f}x "
      f"(rounds: pytorch {min(t['median_seconds_per_frame'] for t in ref):.2f}-{max(t['median_seconds_per_frame'] for t in ref):.2f} s, "
      f"trackon {min(o['median_frame_seconds'] for o in ours):.2f}-{max(o['median_frame_seconds'] for o in ours):.2f} s); "
      f"peak RSS trackon {rss:.0f} MiB, pytorch {trss:.0f} MiB")
PY
