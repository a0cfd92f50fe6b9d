#!/usr/bin/env python3
"""Zero-shot ViT GFLOP/s next to Track-On v1's ViT blocks, 1 and 2 threads, in one run (issue #13).

For each round and thread count, alternating: `trackon bench --method zeroshot --backbone
dinov2_{s,b,l}_14 --feature-size 32` (seeded random weights at the public sizes, 448x448 input,
5 queries) and `TRACKON_PROFILE_BACKBONE=1 trackon bench` (Track-On v1, official configuration), whose
stderr gives the seconds of each interaction block's ViT blocks. The v1 ViT-block operations are counted
as the engine's counter counts them (linear 2mnk, attention 4 n^2 C): ViT-S/14 on the 384x512 input,
n = 1 + 27*36 = 973 tokens, C = 384, 12 blocks, 2 n 12 C^2 + 4 n^2 C per block = 58.76 GFLOP.
Zero-shot GFLOP/s is the whole frame's (ViT blocks + patch embedding + the cosine GEMM).

    benches/scripts/zeroshot_gflops.py TRACKON_BIN [ROUNDS] [--frames F]
"""
import argparse
import json
import re
import statistics
import subprocess

N, C, BLOCKS = 1 + 27 * 36, 384, 12
V1_VIT_GFLOP = BLOCKS * (2 * N * 12 * C * C + 4 * N * N * C) * 1e-9
BACKBONES = ["dinov2_s_14", "dinov2_b_14", "dinov2_l_14"]


def zeroshot(bin_, name, threads, frames):
    out = subprocess.run([bin_, "bench", "--method", "zeroshot", "--backbone", name, "--feature-size", "32",
                          "--frames", str(frames), "--warmup", "1", "--threads", str(threads), "--json"],
                         check=True, capture_output=True, text=True).stdout
    d = json.loads(out)
    return d["gflop_per_second"], d["median_frame_seconds"], d["median_frame_cpu_seconds"], d["gflop_per_frame"]


def v1_vit_blocks(bin_, threads, frames):
    env = dict(__import__("os").environ, TRACKON_PROFILE_BACKBONE="1")
    p = subprocess.run([bin_, "bench", "--frames", str(frames), "--warmup", "1", "--threads", str(threads),
                        "--json"], check=True, capture_output=True, text=True, env=env)
    secs = [float(x) for x in re.findall(r"vit blocks ([0-9.]+) s", p.stderr)]
    per_frame = [sum(secs[i:i + 4]) for i in range(0, len(secs), 4)]
    measured = per_frame[-frames:]  # frame 0 and the warm-up frame come first
    s = statistics.median(measured)
    return V1_VIT_GFLOP / s, s, json.loads(p.stdout)["load_average"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("bin")
    ap.add_argument("rounds", type=int, nargs="?", default=3)
    ap.add_argument("--frames", type=int, default=2)
    a = ap.parse_args()
    rows = []
    for r in range(1, a.rounds + 1):
        for t in (1, 2):
            g, s, load = v1_vit_blocks(a.bin, t, a.frames)
            rows.append(dict(round=r, threads=t, what="v1 ViT-S/14 blocks", gflops=g, s=s, cpu=None,
                             gflop=V1_VIT_GFLOP, load=load))
            for name in BACKBONES:
                g, s, cpu, gf = zeroshot(a.bin, name, t, a.frames)
                rows.append(dict(round=r, threads=t, what=name, gflops=g, s=s, cpu=cpu, gflop=gf, load=None))
            for x in rows[-4:]:
                cpu = f"{x['cpu']:.2f}" if x["cpu"] is not None else "-"
                print(f"round {r} threads {t} {x['what']:<20} {x['gflop']:7.1f} GFLOP {x['s']:7.3f} s "
                      f"{x['gflops']:6.1f} GFLOP/s cpu {cpu}" + (f" load {x['load']}" if x["load"] else ""),
                      flush=True)
    print()
    print(f"{'':<22}{'GFLOP':>8}{'1 thread GFLOP/s':>20}{'2 threads GFLOP/s':>20}{'2t/1t (best)':>14}")
    for what in ["v1 ViT-S/14 blocks"] + BACKBONES:
        sel = [x for x in rows if x["what"] == what]
        one = [x["gflops"] for x in sel if x["threads"] == 1]
        two = [x["gflops"] for x in sel if x["threads"] == 2]
        print(f"{what:<22}{sel[0]['gflop']:>8.1f}{min(one):>11.1f}-{max(one):<8.1f}{min(two):>11.1f}-{max(two):<8.1f}"
              f"{max(two) / max(one):>13.2f}x")


if __name__ == "__main__":
    main()
