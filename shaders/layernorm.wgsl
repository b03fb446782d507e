// LayerNorm over the last dimension of f32 rows (the residual stream), written as O.
// One workgroup per row; two passes (mean, then centred variance) like PyTorch.
// in_row_offset/out_row_offset let the final norm skip the class and register tokens.

struct Params {
    rows: u32,
    dim: u32,
    in_row_offset: u32,
    out_row_offset: u32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<S>;
@group(0) @binding(3) var<storage, read> bias: array<S>;
@group(0) @binding(4) var<storage, read_write> y: array<O>;

const WG: u32 = 64u;
var<workgroup> partial: array<f32, WG>;

fn workgroup_sum(v: f32, lid: u32) -> f32 {
    partial[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if lid < s {
            partial[lid] += partial[lid + s];
        }
        workgroupBarrier();
    }
    let total = partial[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let row = wid.x + wid.y * 65535u;
    if row >= p.rows {
        return; // uniform per workgroup, so no barrier is skipped by part of it
    }
    let lid = lid3.x;
    let base = (row + p.in_row_offset) * p.dim;
    var s = 0.0;
    for (var i = lid; i < p.dim; i += WG) {
        s += x[base + i];
    }
    let mean = workgroup_sum(s, lid) / f32(p.dim);
    var v = 0.0;
    for (var i = lid; i < p.dim; i += WG) {
        let d = x[base + i] - mean;
        v += d * d;
    }
    let inv_std = inverseSqrt(workgroup_sum(v, lid) / f32(p.dim) + p.eps);
    let out_base = (row + p.out_row_offset) * p.dim;
    for (var i = lid; i < p.dim; i += WG) {
        y[out_base + i] = O((x[base + i] - mean) * inv_std * f32(weight[i]) + f32(bias[i]));
    }
}
