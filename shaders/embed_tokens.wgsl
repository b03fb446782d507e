// Patch embedding, step 2 of 2: the token sequence [class, registers..., patches...].
// The patch rows already hold the projected patches; this adds the resized position
// embeddings and writes the class token (with its position embedding) and the register
// tokens, which Meta's model inserts after adding position embeddings, so they get none.
// A batch's images follow each other in x, `tokens` rows each.

struct Params {
    tokens: u32,
    dim: u32,
    registers: u32,
    images: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> cls_token: array<f32>;
@group(0) @binding(2) var<storage, read> register_tokens: array<f32>;
@group(0) @binding(3) var<storage, read> pos_embed: array<f32>; // (1 + patches, D), resized
@group(0) @binding(4) var<storage, read_write> x: array<f32>;

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= p.images * p.tokens * p.dim {
        return;
    }
    let t = (i / p.dim) % p.tokens;
    let d = i % p.dim;
    if t == 0u {
        x[i] = cls_token[d] + pos_embed[d];
    } else if t <= p.registers {
        x[i] = register_tokens[(t - 1u) * p.dim + d];
    } else {
        x[i] = x[i] + pos_embed[(t - p.registers) * p.dim + d];
    }
}
