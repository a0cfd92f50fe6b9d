#!/usr/bin/env python
"""CPU timing anchor for the official Track-On2 streaming Predictor.

The released configuration (config/test.yaml: DINOv3 ViT-S/16+ ViT-Adapter,
D = 256, input 384x512, trained memory 24 extended to 72, delta_v 0.8,
vit_upsample_factor 1.143) with seeded random weights: the DINOv3 ViT is
built from its Hugging Face configuration (no download; AutoModel.from_pretrained
is replaced by a local constructor), the tracker by Track_On2(args). Times
Predictor.forward(video, queries) under torch.no_grad() with
torch.set_num_threads(N), as ../shared/reference/harness/time_ref.py does for
v1: raw frames 480x640 (that script's load_frames), 5 user queries at t = 0 +
the 400 support-grid queries, 7 frames (frame 0 = warm-up, statistics over
frames 1..6). Per-frame times from a wrapper of Predictor.forward_frame;
stages from forward hooks and method wrappers on the official modules
(frame features = preprocessing + backbone + fpn, the decoder's three
attention blocks, projection1, both correlations, re-ranking, projection2,
prediction head; "other" is the rest of the frame). From frame 1 on the
point memory is full (seeded random, unmasked entries; --no-prefill to
skip), as `trackon bench` pre-fills it.

    $REF_PY benches/scripts/time_ref_trackon2.py [--frames 7] [--threads 2] [--json OUT] [--no-prefill] [--backbone-blocks]

--backbone-blocks adds the backbone's parts (the reference side of
`TRACKON_PROFILE_BACKBONE=1 trackon bench --method trackon2`): the SPM, the
patch embeddings, each interaction's injector, DINOv3 layers and
extractor(s) and the projections, per-frame medians in
`median_backbone_block_seconds` (the FPN is timed either way).

Needs the reference venv (torch, transformers >= 4.56 with dinov3_vit) and
the mmcv shim of ../shared/reference/harness/shim on the path (added below).
"""
import argparse
import json
import os
import resource
import statistics
import sys
import time
from collections import defaultdict

HERE = os.path.dirname(os.path.abspath(__file__))
REF = os.path.normpath(os.path.join(HERE, "..", "..", "..", "shared", "reference"))
for p in (os.path.join(REF, "harness", "shim"), os.path.join(REF, "harness"), os.path.join(REF, "trackon2_ref")):
    if os.path.isdir(p) and p not in sys.path:
        sys.path.insert(0, p)

import torch  # noqa: E402
import transformers  # noqa: E402
from transformers import DINOv3ViTConfig, DINOv3ViTModel  # noqa: E402

VITS16PLUS = dict(hidden_size=384, num_attention_heads=6, num_hidden_layers=12, intermediate_size=1536,
                  num_register_tokens=4, patch_size=16, rope_theta=100.0, layer_norm_eps=1e-5,
                  use_gated_mlp=True, hidden_act="silu", key_bias=False, query_bias=True, value_bias=True,
                  proj_bias=True, mlp_bias=True, layerscale_value=1.0, pos_embed_rescale=2.0)


def local_from_pretrained(name, *a, **k):
    torch.manual_seed(1234)
    return DINOv3ViTModel(DINOv3ViTConfig(**VITS16PLUS)).eval()


transformers.AutoModel.from_pretrained = local_from_pretrained

from model.trackon_predictor import Predictor  # noqa: E402


class Args:
    input_size = [384, 512]
    M = 24
    D = 256
    K = 16
    decoder_layer_num = 3
    predicton_head_layer_num = 3
    rerank_layer_num = 3
    vit_backbone = "dinov3_s_plus"
    vit_upsample_factor = 1.143
    grad_checkpoint = False
    M_i = 72
    delta_v = 0.8


def rss_mib():
    vals = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmRSS", "VmHWM")):
                k, v = line.split(":")
                vals[k] = int(v.split()[0]) / 1024.0
    return vals


def load_frames(n, path):
    """(n, 480, 640, 3) uint8 and a description of the source: the frames of
    ../shared/reference/sample.mp4 resized to 480x640 as harness/time_ref.py's
    load_frames gives them (that module cannot be imported here: it imports the
    v1 source, whose `model` package clashes with Track-On2's), else smooth
    seeded synthetic frames."""
    import torch.nn.functional as F
    if path is None:
        path = os.path.join(REF, "sample.mp4")
    if os.path.exists(path):
        try:
            import imageio_ffmpeg
            import numpy as np
            gen = imageio_ffmpeg.read_frames(path)
            meta = next(gen)
            w, h = meta["size"]
            frames = []
            for raw in gen:
                frames.append(torch.from_numpy(np.frombuffer(raw, dtype=np.uint8).reshape(h, w, 3).copy()))
                if len(frames) == n:
                    break
            gen.close()
            v = torch.stack(frames)
            src = f"{path} ({len(frames)} frames of {h}x{w}"
            if (h, w) != (480, 640):
                v = F.interpolate(v.permute(0, 3, 1, 2).float(), size=(480, 640), mode="bilinear",
                                  align_corners=False).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
                src += ", resized to 480x640"
            if len(frames) == n:
                return v.contiguous(), src + ")"
        except Exception as e:  # no decoder / bad file
            print(f"video decode unavailable ({type(e).__name__}: {e}); using synthetic frames", file=sys.stderr)
    g = torch.Generator().manual_seed(31337)
    low = torch.rand(n, 3, 15, 20, generator=g)
    v = F.interpolate(low, size=(480, 640), mode="bilinear", align_corners=False) * 255
    return v.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous(), "synthetic (480x640)"


def reset_hwm():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# Stages timed per frame. Top level (they partition the frame with "other"):
TOP_STAGES = ["frame_features", "feature_attention", "query_attention", "memory_attention", "projection1",
              "correlation", "rerank", "projection2", "prediction_head"]
# Inside frame_features (reported, not part of the partition):
NESTED_STAGES = ["backbone", "fpn"]
# With --backbone-blocks, inside backbone (reported, not part of the partition):
BLOCK_STAGES = ["spm", "embeddings", "injectors", "vit_layers", "extractors", "projections"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--video", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-prefill", action="store_true",
                    help="do not fill the point memory before frame 1 (by default every slot of every query "
                         "holds a seeded random, unmasked entry from frame 1 on, as `trackon bench` pre-fills; "
                         "the reference's cost does not depend on it: its memory attention always runs over "
                         "all M_i + 1 slots with a key mask)")
    ap.add_argument("--backbone-blocks", action="store_true",
                    help="also time the backbone's parts (SPM, embeddings, injectors, DINOv3 layers, "
                         "extractors, projections)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)

    t0 = time.perf_counter()
    torch.manual_seed(0)
    pred = Predictor(Args(), checkpoint_path=None, support_grid_size=20)
    with torch.no_grad():  # seeded perturbation so no stage is degenerate
        g = torch.Generator().manual_seed(7)
        for n, p in pred.model.named_parameters():
            if "dinov3" not in n:
                p.add_(torch.randn(p.shape, generator=g) * 0.01)
    build_s = time.perf_counter() - t0
    n_params = sum(p.numel() for p in pred.model.parameters())
    m = pred.model
    vit = m.backbone.vit_encoder.dinov3.config if hasattr(m.backbone, "vit_encoder") else None

    frames_u8, src = load_frames(a.frames, a.video)
    video = frames_u8.permute(0, 3, 1, 2).float().unsqueeze(0)  # (1, T, 3, 480, 640) in [0, 255]
    H, W = frames_u8.shape[1:3]
    user = torch.tensor([[0, 320.0, 240.0], [0, 100.5, 60.25], [0, 600.0, 400.0],
                         [0, 5.0, 470.0], [0, 455.5, 120.75]], dtype=torch.float32)

    stage = defaultdict(lambda: defaultdict(float))
    frame_no = {"t": -1}
    per_frame = []

    def add(name, dt):
        stage[frame_no["t"]][name] += dt

    def hook(mod, name):
        st = {}
        mod.register_forward_pre_hook(lambda *_: st.__setitem__("t0", time.perf_counter()))
        mod.register_forward_hook(lambda *_: add(name, time.perf_counter() - st["t0"]))

    def wrap(obj, attr, name):
        orig_fn = getattr(obj, attr)

        def f(*args, **kw):
            s0 = time.perf_counter()
            out = orig_fn(*args, **kw)
            add(name, time.perf_counter() - s0)
            return out

        setattr(obj, attr, f)

    hook(m.backbone, "backbone")
    hook(m.fpn, "fpn")
    if a.backbone_blocks:
        enc = m.backbone.vit_encoder
        hook(enc.spm, "spm")
        hook(enc.dinov3.embeddings, "embeddings")
        for layer in enc.dinov3.layer:
            hook(layer, "vit_layers")
        for inter in enc.interactions:
            hook(inter.injector, "injectors")
            hook(inter.extractor, "extractors")
            for ex in (inter.extra_extractors or []):
                hook(ex, "extractors")
        for proj in m.backbone.projections:
            hook(proj, "projections")
    for i in range(m.decoder_layer_num):
        hook(m.feature_attention[i], "feature_attention")
        hook(m.query_attention[i], "query_attention")
        hook(m.memory_attention[i], "memory_attention")
    hook(m.projection1, "projection1")
    hook(m.reranking_head, "rerank")
    hook(m.projection2, "projection2")
    hook(m.prediction_head, "prediction_head")
    wrap(m, "multiscale_correlation", "correlation")
    wrap(m, "extract_frame_features", "frame_features")
    orig = pred.forward_frame
    prefill = not a.no_prefill

    def timed_frame(*args, **kw):
        frame_no["t"] += 1
        if prefill and frame_no["t"] == 1:
            # every slot of every started query: seeded random, unmasked
            gm = torch.Generator().manual_seed(11)
            n = pred.N
            scale = float(pred.q_init[:n].std())
            pred.point_memory[:n] = torch.randn(pred.point_memory[:n].shape, generator=gm) * scale
            pred.temporal_mask[:n] = False
        s = time.perf_counter()
        out = orig(*args, **kw)
        per_frame.append(time.perf_counter() - s)
        return out

    pred.forward_frame = timed_frame
    rss_before = rss_mib()
    hwm_reset = reset_hwm()
    with torch.no_grad():
        s = time.perf_counter()
        points, vis = pred(video, user.unsqueeze(0).clone())
        total = time.perf_counter() - s
    rss_after = rss_mib()
    timed = list(range(1, len(per_frame)))
    med = {k: statistics.median([stage[t][k] for t in timed]) for k in TOP_STAGES + NESTED_STAGES}
    blocks = {k: round(statistics.median([stage[t][k] for t in timed]), 4) for k in BLOCK_STAGES} \
        if a.backbone_blocks else None
    med["other (memory roll, glue)"] = statistics.median(
        [per_frame[t] - sum(stage[t][k] for k in TOP_STAGES) for t in timed])
    res = dict(
        machine=dict(cpu_threads=a.threads, torch=torch.__version__, transformers=transformers.__version__,
                     nproc=os.cpu_count()),
        model=dict(n_parameters=n_params, input_size=Args.input_size, memory=f"{Args.M}->{Args.M_i}",
                   D=Args.D, vit=dict(hidden_size=vit.hidden_size, layers=vit.num_hidden_layers,
                                      heads=vit.num_attention_heads, patch=vit.patch_size) if vit else None,
                   n_queries=int(user.shape[0]) + 400, build_seconds=round(build_s, 2)),
        video=dict(source=src, raw_hw=[H, W], frames=len(per_frame), warmup_frames=1, timed_frames=len(timed)),
        prefilled_memory=prefill,
        frame0_seconds=round(per_frame[0], 3),
        per_frame_seconds=[round(x, 3) for x in per_frame],
        median_seconds_per_frame=round(statistics.median([per_frame[t] for t in timed]), 3),
        median_stage_seconds={k: round(v, 4) for k, v in med.items()},
        median_backbone_block_seconds=blocks,
        stage_notes="frame_features = /255 + resize + backbone (ViT-Adapter + projections) + fpn; backbone and "
                    "fpn are inside it; the top-level stages and 'other' partition the frame",
        total_inference_seconds=round(total, 2),
        rss_mib=dict(before_inference=round(rss_before.get("VmRSS", 0), 1),
                     after_inference=round(rss_after.get("VmRSS", 0), 1),
                     peak_during_inference=round(rss_after.get("VmHWM", 0), 1) if hwm_reset else None,
                     peak_process_ru_maxrss=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)),
        sanity=dict(points_shape=list(points.shape), visible_fraction=float(vis.float().mean())),
    )
    print(json.dumps(res, indent=1))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
