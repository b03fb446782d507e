// Multi-head self-attention, flash style: softmax(q k^T * scale) v without ever storing
// the T x T score matrix (2,501 tokens x 6 heads in f32 would exceed a 128 MiB binding).
// One invocation per query row of one head keeps its running max, running sum and output
// accumulator; the workgroup stages BK keys/values at a time in workgroup memory so every
// key is fetched from global memory once per 64 queries.
// Input qkv is the fused projection (T, 3*D) in PyTorch's order [q heads | k heads | v heads].
// A batch of images is one workgroup layer each (z): image i's qkv rows start at row
// i * image_rows, its output rows at i * tokens; no image attends to another's tokens.

struct Params {
    tokens: u32,
    dim: u32,
    scale: f32,
    image_rows: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<S>;
@group(0) @binding(2) var<storage, read_write> out: array<S>;

const HD: u32 = 64u;   // DINOv2 uses 64-dim heads at every size (S, B, L, g)
const HD4: u32 = 16u;
const BQ: u32 = 64u;
const BK: u32 = 32u;

var<workgroup> k_tile: array<vec4<f32>, 512>; // [BK][HD4]
var<workgroup> v_tile: array<vec4<f32>, 512>;

fn load4(base: u32, i: u32) -> vec4<f32> {
    let j = base + i;
    return vec4<f32>(f32(qkv[j]), f32(qkv[j + 1u]), f32(qkv[j + 2u]), f32(qkv[j + 3u]));
}

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let lid = lid3.x;
    let head = wid.y;
    let query = wid.x * BQ + lid;
    let stride = 3u * p.dim;
    let head_off = head * HD;
    let base = wid.z * p.image_rows * stride;
    let valid_query = query < p.tokens;
    let qrow = min(query, p.tokens - 1u);

    var q: array<vec4<f32>, HD4>;
    var acc: array<vec4<f32>, HD4>;
    for (var d = 0u; d < HD4; d++) {
        q[d] = load4(base, qrow * stride + head_off + d * 4u) * p.scale;
        acc[d] = vec4<f32>(0.0);
    }
    var m = -3.0e38;
    var l = 0.0;

    for (var k0 = 0u; k0 < p.tokens; k0 += BK) {
        // 64 invocations stage BK*HD4 = 512 vec4 of K and of V: 8 each.
        for (var e = lid; e < BK * HD4; e += BQ) {
            let key = min(k0 + e / HD4, p.tokens - 1u);
            let d4 = (e % HD4) * 4u;
            k_tile[e] = load4(base, key * stride + p.dim + head_off + d4);
            v_tile[e] = load4(base, key * stride + 2u * p.dim + head_off + d4);
        }
        workgroupBarrier();
        let n_keys = min(BK, p.tokens - k0);
        var s: array<f32, BK>;
        var tile_max = -3.0e38;
        for (var j = 0u; j < BK; j++) {
            var dotv = 0.0;
            for (var d = 0u; d < HD4; d++) {
                dotv += dot(q[d], k_tile[j * HD4 + d]);
            }
            s[j] = select(-3.0e38, dotv, j < n_keys);
            tile_max = max(tile_max, s[j]);
        }
        let m_new = max(m, tile_max);
        let rescale = exp(m - m_new);
        l *= rescale;
        for (var d = 0u; d < HD4; d++) {
            acc[d] *= rescale;
        }
        for (var j = 0u; j < BK; j++) {
            let pj = select(0.0, exp(s[j] - m_new), j < n_keys);
            l += pj;
            for (var d = 0u; d < HD4; d++) {
                acc[d] += pj * v_tile[j * HD4 + d];
            }
        }
        m = m_new;
        workgroupBarrier();
    }

    if valid_query {
        let inv_l = 1.0 / l;
        let o = (wid.z * p.tokens + query) * p.dim + head_off;
        for (var d = 0u; d < HD4; d++) {
            let r = acc[d] * inv_l;
            out[o + d * 4u] = S(r.x);
            out[o + d * 4u + 1u] = S(r.y);
            out[o + d * 4u + 2u] = S(r.z);
            out[o + d * 4u + 3u] = S(r.w);
        }
    }
}
