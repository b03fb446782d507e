"""Seeded, non-trivial DINOv2 weights and inputs, bit-identical to src/weights/seeded.rs.

Each value is a hash of (seed, tensor name, element index) -> uniform in [-1, 1) -> scaled
and offset per tensor kind, all in float32, so Rust regenerates exactly the same tensors
without the fixtures having to carry 88 MB of weights.
"""
import math

import numpy as np

MASK64 = (1 << 64) - 1


def fnv1a64(s: str) -> int:
    h = 0xCBF29CE484222325
    for b in s.encode():
        h ^= b
        h = (h * 0x100000001B3) & MASK64
    return h


def splitmix64(z: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = z + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def uniform(name: str, seed: int, n: int) -> np.ndarray:
    """n float32 values in [-1, 1)."""
    base = (fnv1a64(name) ^ ((seed * 0x9E3779B97F4A7C15) & MASK64)) & MASK64
    with np.errstate(over="ignore"):
        z = np.uint64(base) + np.arange(n, dtype=np.uint64)
    u = (splitmix64(z) >> np.uint64(40)).astype(np.float32) / np.float32(16777216.0)
    return u * np.float32(2.0) - np.float32(1.0)


def rule(name: str, shape) -> tuple:
    """(scale, offset) for a tensor in Meta's naming."""
    if name.endswith("mask_token"):
        return 0.0, 0.0
    if name in ("cls_token", "register_tokens", "pos_embed"):
        return 0.5, 0.0
    if name == "patch_embed.proj.weight":
        return 0.05, 0.0
    if name.endswith("ls1.gamma") or name.endswith("ls2.gamma"):
        return 0.4, 0.5
    if ("norm" in name.split(".")[-2]) and name.endswith(".weight"):
        return 0.3, 1.0
    if name.endswith("attn.qkv.weight"):
        return 0.17, 0.0
    if name.endswith(".weight"):
        return float(np.float32(1.0 / math.sqrt(shape[1]))), 0.0
    if name.endswith(".bias"):
        return 0.1, 0.0
    raise ValueError(f"no seeding rule for {name}")


def tensor(name: str, shape, seed: int) -> np.ndarray:
    n = int(np.prod(shape))
    scale, offset = rule(name, shape)
    v = uniform(name, seed, n) * np.float32(scale) + np.float32(offset)
    return v.reshape(shape).astype(np.float32)


def image_input(h: int, w: int, seed: int) -> np.ndarray:
    """A normalised (1, 3, h, w) input in [-2, 2)."""
    return (uniform(f"input_{h}x{w}", seed, 3 * h * w) * np.float32(2.0)).reshape(1, 3, h, w)
