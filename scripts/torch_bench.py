"""PyTorch baseline for the GPU benchmark: DINOv2 ViT-S/14 forward (patch tokens after the
final norm, as the authors' node uses) in CUDA fp16 and fp32, ms per image.

Uses Meta's model code when the `dinov2` package is importable, otherwise an equivalent
ViT-S/14 written here (same shapes and operations; timing only, random weights).
Run: python3 scripts/torch_bench.py [--sizes 224,448,700] [--frames 10] [--json OUT]
"""
import argparse
import json
import math
import time

import torch
from torch import nn


class Block(nn.Module):
    def __init__(self, d=384, heads=6):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(d, eps=1e-6), nn.LayerNorm(d, eps=1e-6)
        self.qkv, self.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.fc1, self.fc2 = nn.Linear(d, 4 * d), nn.Linear(4 * d, d)
        self.ls1, self.ls2 = nn.Parameter(torch.ones(d)), nn.Parameter(torch.ones(d))
        self.heads = heads

    def forward(self, x):
        b, t, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).reshape(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        a = nn.functional.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, t, d)
        x = x + self.ls1 * self.proj(a)
        return x + self.ls2 * self.fc2(nn.functional.gelu(self.fc1(self.norm2(x))))


class VitS14(nn.Module):
    def __init__(self):
        super().__init__()
        self.patch = nn.Conv2d(3, 384, 14, 14)
        self.cls = nn.Parameter(torch.zeros(1, 1, 384))
        self.pos = nn.Parameter(torch.zeros(1, 1370, 384))
        self.blocks = nn.ModuleList(Block() for _ in range(12))
        self.norm = nn.LayerNorm(384, eps=1e-6)

    def forward(self, x):
        h, w = x.shape[2] // 14, x.shape[3] // 14
        p = self.patch(x).flatten(2).transpose(1, 2)
        pos = self.pos[:, 1:].reshape(1, 37, 37, 384).permute(0, 3, 1, 2)
        pos = nn.functional.interpolate(pos, scale_factor=((h + 0.1) / 37, (w + 0.1) / 37), mode="bicubic")
        x = torch.cat([self.cls + self.pos[:, :1], p + pos.flatten(2).transpose(1, 2)], 1)
        for b in self.blocks:
            x = b(x)
        return self.norm(x)[:, 1:]


def model():
    try:
        from dinov2.models.vision_transformer import vit_small
        m = vit_small(patch_size=14, img_size=518, init_values=1.0, block_chunks=0)
        return "Meta dinov2 code", lambda x: m.get_intermediate_layers(x, n=1)[0], m
    except ImportError:
        m = VitS14()
        return "stepp's ViT-S/14 equivalent", m, m


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="224,448,700")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--json")
    args = ap.parse_args()
    dev = torch.device("cuda")
    name, fwd, m = model()
    print(f"torch {torch.__version__}, {torch.cuda.get_device_name(0)}, {name}")
    rows = []
    for dtype in (torch.float16, torch.float32):
        m.to(dev, dtype).eval()
        for s in map(int, args.sizes.split(",")):
            x = torch.randn(1, 3, s, s, device=dev, dtype=dtype)
            with torch.no_grad():
                for _ in range(3):
                    fwd(x)
                torch.cuda.synchronize()
                ts = []
                for _ in range(args.frames):
                    t = time.perf_counter()
                    fwd(x)
                    torch.cuda.synchronize()
                    ts.append((time.perf_counter() - t) * 1e3)
            ts.sort()
            rows.append({"size": s, "dtype": str(dtype), "min_ms": ts[0], "median_ms": ts[len(ts) // 2]})
            print(f"torch {s}x{s} {dtype}: min {ts[0]:.2f} ms, median {ts[len(ts) // 2]:.2f} ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": torch.cuda.get_device_name(0), "model": name, "results": rows}, f, indent=2)


if __name__ == "__main__":
    main()
