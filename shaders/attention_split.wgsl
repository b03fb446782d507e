// Attention split into matmuls, one head at a time (scores in f32, probabilities stored as S), for adapters where the matmul kernel
// runs far faster than the flash kernel (CPU adapters such as lavapipe): scores = q k^T
// (matmul), row softmax (here), out = p v (matmul against v transposed, here). The outer
// matmul kernel, which reads B as K x N, gets k transposed for q k^T (here) and reads v as
// it lies in qkv for p v (qkv then has its token rows padded to 4 with zeros). The T x T
// score matrix of one head in f32 (25 MB at 700x700) fits any binding; all heads at once
// would not. Rows are padded to a multiple of 4 with zeros so the vec4 matmul can read them.

struct Params {
    tokens: u32,
    dim: u32,
    head: u32,
    stride: u32, // padded row length of the score matrix and of k^T / v^T
    qkv_offset: u32, // where this image's rows start in qkv (image i of a batch)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> scores: array<f32>;
@group(0) @binding(2) var<storage, read> qkv: array<S>;
@group(0) @binding(3) var<storage, read_write> head_t: array<S>;
// Probabilities in pairs: a pair of f16 is one 32-bit store (stride is a multiple of 4).
@group(0) @binding(4) var<storage, read_write> probs: array<vec2<S>>;

const WG: u32 = 64u;
var<workgroup> red: array<f32, 64>;

fn reduce_max(v: f32, lid: u32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if lid < s {
            red[lid] = max(red[lid], red[lid + s]);
        }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

fn reduce_sum(v: f32, lid: u32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if lid < s {
            red[lid] += red[lid + s];
        }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

// The three passes over one score row, by invocation `lid` of `n` (the reductions
// between them are the caller's): the row's partial maximum, exp(s - m) in place with its
// partial sum, and the probabilities (zero in the padding past the last token).
fn row_max(base: u32, lid: u32, n: u32) -> f32 {
    var m = -3.0e38;
    for (var j = lid; j < p.tokens; j += n) {
        m = max(m, scores[base + j]);
    }
    return m;
}

fn row_exp(base: u32, m: f32, lid: u32, n: u32) -> f32 {
    var s = 0.0;
    for (var j = lid; j < p.tokens; j += n) {
        let e = exp(scores[base + j] - m);
        scores[base + j] = e;
        s += e;
    }
    return s;
}

fn row_probs(base: u32, inv: f32, lid: u32, n: u32) {
    for (var j2 = lid; j2 < p.stride / 2u; j2 += n) {
        let j = 2u * j2;
        store_probs(base, j2, vec2<f32>(scores[base + j], scores[base + j + 1u]) * inv);
    }
}

// Probabilities 2 j2 and 2 j2 + 1 of the row at `base`, zero past the last token.
fn store_probs(base: u32, j2: u32, e: vec2<f32>) {
    let j = vec2<u32>(2u * j2, 2u * j2 + 1u);
    probs[base / 2u + j2] = vec2<S>(select(vec2<f32>(0.0), e, j < vec2<u32>(p.tokens)));
}

// One workgroup per row of scores (already scaled by 1/sqrt(d)).
@compute @workgroup_size(64, 1, 1)
fn softmax_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let row = wid.x + wid.y * 65535u;
    if row >= p.tokens {
        return;
    }
    let lid = lid3.x;
    let base = row * p.stride;
    let m = reduce_max(row_max(base, lid, WG), lid);
    let inv = 1.0 / reduce_sum(row_exp(base, m, lid, WG), lid);
    row_probs(base, inv, lid, WG);
}

// One head's k or v transposed: (64, stride), zero past the last token. PART picks the
// slice of qkv: 1 = k (B of q k^T for the outer matmul kernel, which reads B as K x N),
// 2 = v (B of p v for the kernels that read B as N x K).
override PART: u32 = 2u;

@compute @workgroup_size(64, 1, 1)
fn transpose_head(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= 64u * p.stride {
        return;
    }
    let d = i / p.stride;
    let j = i % p.stride;
    var v = S(0.0);
    if j < p.tokens {
        v = qkv[p.qkv_offset + j * 3u * p.dim + PART * p.dim + p.head * 64u + d];
    }
    head_t[i] = v;
}
