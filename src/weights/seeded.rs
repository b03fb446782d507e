//! Seeded, non-trivial DINOv2 weights and inputs, bit-identical to `scripts/seeded.py`.
//! Tests compare the engine with Meta's model on these without shipping the weights, and
//! the demo uses them when no real DINOv2 checkpoint is present (saying so).

use std::collections::BTreeMap;
use std::path::PathBuf;

use super::{DType, Tensor, TensorMap};

/// FNV-1a of a string: names to seeds.
pub fn fnv1a64(s: &str) -> u64 {
    let mut h: u64 = 0xCBF29CE484222325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001B3);
    }
    h
}

fn splitmix64(z: u64) -> u64 {
    let z = z.wrapping_add(0x9E3779B97F4A7C15);
    let z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
    let z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
    z ^ (z >> 31)
}

/// A seeded, portable random stream (splitmix64): training's split and initialisation,
/// the fuzzer's mutations.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        let z = splitmix64(self.0);
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        z
    }

    /// Uniform in 0..n (0 when n is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
        }
    }

    /// Uniform in [0, 1), 24 bits.
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = (self.next_u64() % (i as u64 + 1)) as usize;
            v.swap(i, j);
        }
    }
}

/// `n` f32 values in [-1, 1), a pure function of (name, seed, index).
pub fn uniform(name: &str, seed: u64, n: usize) -> Vec<f32> {
    let base = fnv1a64(name) ^ seed.wrapping_mul(0x9E3779B97F4A7C15);
    (0..n as u64)
        .map(|i| {
            let u = (splitmix64(base.wrapping_add(i)) >> 40) as f32 / 16777216.0;
            u * 2.0 - 1.0
        })
        .collect()
}

/// (scale, offset) per tensor kind, in Meta's naming; mirrors `seeded.rule`.
fn rule(name: &str, shape: &[usize]) -> (f32, f32) {
    let parts: Vec<&str> = name.split('.').collect();
    let parent = if parts.len() >= 2 {
        parts[parts.len() - 2]
    } else {
        ""
    };
    if name.ends_with("mask_token") {
        (0.0, 0.0)
    } else if ["cls_token", "register_tokens", "pos_embed"].contains(&name) {
        (0.5, 0.0)
    } else if name == "patch_embed.proj.weight" {
        (0.05, 0.0)
    } else if name.ends_with("ls1.gamma") || name.ends_with("ls2.gamma") {
        (0.4, 0.5)
    } else if parent.contains("norm") && name.ends_with(".weight") {
        (0.3, 1.0)
    } else if name.ends_with("attn.qkv.weight") {
        (0.17, 0.0)
    } else if name.ends_with(".weight") {
        ((1.0 / (shape[1] as f64).sqrt()) as f32, 0.0)
    } else {
        (0.1, 0.0)
    }
}

pub fn tensor(name: &str, shape: &[usize], seed: u64) -> Tensor {
    let n = shape.iter().product();
    let (scale, offset) = rule(name, shape);
    Tensor {
        shape: shape.to_vec(),
        dtype: DType::F32,
        data: uniform(name, seed, n)
            .into_iter()
            .map(|u| u * scale + offset)
            .collect(),
    }
}

/// A full DINOv2 state dict in Meta's layout for a ViT/14 of the given size.
pub fn dinov2_state_dict(
    embed_dim: usize,
    depth: usize,
    registers: usize,
    pos_grid: usize,
    seed: u64,
) -> TensorMap {
    let d = embed_dim;
    let mut shapes: Vec<(String, Vec<usize>)> = vec![
        ("cls_token".into(), vec![1, 1, d]),
        ("pos_embed".into(), vec![1, 1 + pos_grid * pos_grid, d]),
        ("mask_token".into(), vec![1, d]),
        ("patch_embed.proj.weight".into(), vec![d, 3, 14, 14]),
        ("patch_embed.proj.bias".into(), vec![d]),
        ("norm.weight".into(), vec![d]),
        ("norm.bias".into(), vec![d]),
    ];
    if registers > 0 {
        shapes.push(("register_tokens".into(), vec![1, registers, d]));
    }
    for i in 0..depth {
        let b = |s: &str| format!("blocks.{i}.{s}");
        for (n, s) in [
            ("norm1.weight", vec![d]),
            ("norm1.bias", vec![d]),
            ("attn.qkv.weight", vec![3 * d, d]),
            ("attn.qkv.bias", vec![3 * d]),
            ("attn.proj.weight", vec![d, d]),
            ("attn.proj.bias", vec![d]),
            ("ls1.gamma", vec![d]),
            ("norm2.weight", vec![d]),
            ("norm2.bias", vec![d]),
            ("mlp.fc1.weight", vec![4 * d, d]),
            ("mlp.fc1.bias", vec![4 * d]),
            ("mlp.fc2.weight", vec![d, 4 * d]),
            ("mlp.fc2.bias", vec![d]),
            ("ls2.gamma", vec![d]),
        ] {
            shapes.push((b(n), s));
        }
    }
    let tensors: BTreeMap<String, Tensor> = shapes
        .into_iter()
        .map(|(n, s)| {
            let t = tensor(&n, &s, seed);
            (n, t)
        })
        .collect();
    TensorMap {
        path: PathBuf::from(format!(
            "<seeded DINOv2 ViT/14, dim {d}, depth {depth}, seed {seed}>"
        )),
        tensors,
    }
}

/// A normalised (3, h, w) input in [-2, 2), as `seeded.image_input`.
pub fn image_input(h: usize, w: usize, seed: u64) -> Vec<f32> {
    uniform(&format!("input_{h}x{w}"), seed, 3 * h * w)
        .into_iter()
        .map(|v| v * 2.0)
        .collect()
}
