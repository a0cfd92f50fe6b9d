#!/usr/bin/env python
"""The official Track-On v1 backbone (DINOv2 ViT-S/14 + ViT-Adapter) timed by
sub-module with forward hooks, at the official configuration with seeded
random weights (built as ../shared/reference/harness/time_ref.py builds it),
on frames of sample.mp4: the reference side of `TRACKON_PROFILE_BACKBONE=1
trackon bench`.

    TRACKON_REF=../shared/reference/trackon_ref \
      $HOME/.cache/trackon-ref-venv/bin/python benches/scripts/time_ref_backbone.py [--frames 4] [--threads 2]

(the harness folder is found beside TRACKON_REF, or set TRACKON_REF_HARNESS)

Prints per-frame medians (frame 0 is a warm-up) of: spm, patch_embed, each
interaction's injector / ViT blocks / extractor(s), the f1 tail (up + norms)
and the whole encode_frames_online.
"""
import argparse
import os
import statistics
import sys
import time
from collections import defaultdict

HARNESS = os.environ.get("TRACKON_REF_HARNESS") or os.path.join(
    os.path.dirname(os.path.abspath(os.environ.get("TRACKON_REF", "../shared/reference/trackon_ref"))), "harness")
sys.path.insert(0, HARNESS)
os.chdir(HARNESS)

import golden_common as gc  # noqa: E402
import torch  # noqa: E402
import time_ref  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    cfg = gc.CASES["official"]
    args = gc.make_args(cfg, "official")
    model = gc.build_model(cfg, args, cfg["seed"])
    gc.perturb(model, cfg["seed"], cfg["vis_thr"])
    gc.prepare_eval(model, cfg)
    frames_u8, _ = time_ref.load_frames(a.frames, None)
    video = gc.video_to_model_input(frames_u8)  # (1, T, 3, H, W)
    bb = model.backbone
    enc = bb.vit_encoder
    acc = defaultdict(float)

    def timed(mod, name):
        st = {}
        mod.register_forward_pre_hook(lambda m, i: st.__setitem__("t", time.perf_counter()))
        mod.register_forward_hook(lambda m, i, o: acc.__setitem__(name, acc[name] + time.perf_counter() - st["t"]))

    timed(enc.spm, "spm")
    timed(enc.patch_embed, "patch_embed")
    for blk in enc.blocks:
        timed(blk, "vit_blocks")
    for it in enc.interactions:
        timed(it.injector, "injectors")
        timed(it.extractor, "extractors")
        if it.extra_extractors is not None:
            for e in it.extra_extractors:
                timed(e, "extractors")
    timed(enc.up, "f1_up")
    per = defaultdict(list)
    with torch.no_grad():
        for t in range(a.frames):
            acc.clear()
            t0 = time.perf_counter()
            bb.encode_frames_online(video[:, t])
            total = time.perf_counter() - t0
            if t == 0:
                continue
            for k, v in acc.items():
                per[k].append(v)
            per["backbone"].append(total)
    print(f"reference backbone, {a.threads} thread(s), median of {a.frames - 1} frames (s/frame):")
    for k in ["spm", "patch_embed", "injectors", "vit_blocks", "extractors", "f1_up", "backbone"]:
        if per[k]:
            print(f"  {k:<12} {statistics.median(per[k]):.3f}")


if __name__ == "__main__":
    sys.exit(main())
