// C[M,N] = epilogue(A[M,K] . B[N,K]^T + bias[N]) tiled through workgroup memory:
// a 64x64 output tile per workgroup of 16x16 invocations, 4x4 outputs each, K in steps of 16.
// This is the variant for real GPUs, where every loaded element is reused 64 times from
// workgroup memory instead of being fetched again from global memory.
// The host prepends the element aliases: S (activations/weights) and O (output).

struct Params {
    m: u32,
    n: u32,
    k: u32,
    c_row_offset: u32,
    // row strides and element offsets: attention multiplies per-head slices of qkv
    lda: u32,
    ldb: u32,
    ldc: u32,
    a_off: u32,
    b_off: u32,
    c_off: u32,
    alpha: f32,
    has_bias: u32,
}

// 0: bias, 1: bias + exact GELU, 2: C = C + gamma * (acc + bias) (LayerScale + residual),
// 3: bias + ReLU (the autoencoder)
override EPILOGUE: u32 = 0u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<S>;
@group(0) @binding(2) var<storage, read> b: array<S>;
@group(0) @binding(3) var<storage, read> bias: array<S>;
@group(0) @binding(4) var<storage, read> gamma: array<S>;
@group(0) @binding(5) var<storage, read_write> c: array<O>;
// rows[0] caps M at run time: the number of superpixels is only known on the GPU.
@group(0) @binding(6) var<storage, read> rows: array<u32>;

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

// Stored k-major so that the inner product loop reads 4 consecutive rows/cols as a vec4.
var<workgroup> a_tile: array<vec4<f32>, 256>; // [BK][BM/4]
var<workgroup> b_tile: array<vec4<f32>, 256>; // [BK][BN/4]

fn load_a(row: u32, kk: u32) -> f32 {
    if row < p.m && kk < p.k {
        return f32(a[p.a_off + row * p.lda + kk]);
    }
    return 0.0;
}

fn load_b(col: u32, kk: u32) -> f32 {
    if col < p.n && kk < p.k {
        return f32(b[p.b_off + col * p.ldb + kk]);
    }
    return 0.0;
}

fn epilogue(row: u32, col: u32, acc: f32) {
    var v = p.alpha * acc;
    if p.has_bias != 0u {
        v += f32(bias[col]);
    }
    let idx = p.c_off + (row + p.c_row_offset) * p.ldc + col;
    if EPILOGUE == 1u {
        c[idx] = O(gelu_erf(v));
    } else if EPILOGUE == 3u {
        c[idx] = O(max(v, 0.0));
    } else if EPILOGUE == 2u {
        c[idx] = O(f32(c[idx]) + f32(gamma[col]) * v);
    } else {
        c[idx] = O(v);
    }
}

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let m = min(p.m, rows[0]);
    let tile_row = wid.y * BM;
    let tile_col = wid.x * BN;
    let t = lid.y * 16u + lid.x;
    // Loader mapping: each invocation fetches 4 rows of A and 4 rows of B for one k.
    let load_k = t % BK;
    let load_r4 = t / BK; // 0..15, covers 4 consecutive rows each
    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        let kk = k0 + load_k;
        let r = load_r4 * 4u;
        a_tile[load_k * 16u + load_r4] = vec4<f32>(
            load_a(tile_row + r, kk), load_a(tile_row + r + 1u, kk),
            load_a(tile_row + r + 2u, kk), load_a(tile_row + r + 3u, kk));
        b_tile[load_k * 16u + load_r4] = vec4<f32>(
            load_b(tile_col + r, kk), load_b(tile_col + r + 1u, kk),
            load_b(tile_col + r + 2u, kk), load_b(tile_col + r + 3u, kk));
        workgroupBarrier();
        for (var k = 0u; k < BK; k++) {
            let av = a_tile[k * 16u + lid.y];
            let bv = b_tile[k * 16u + lid.x];
            acc[0] += av.x * bv;
            acc[1] += av.y * bv;
            acc[2] += av.z * bv;
            acc[3] += av.w * bv;
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let row = tile_row + lid.y * 4u + i;
        if row < m {
            for (var j = 0u; j < 4u; j++) {
                let col = tile_col + lid.x * 4u + j;
                if col < p.n {
                    epilogue(row, col, acc[i][j]);
                }
            }
        }
    }
}
