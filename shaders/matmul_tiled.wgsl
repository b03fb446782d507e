// Matmul (see matmul_common.wgsl) tiled through workgroup memory:
// a 64x64 output tile per workgroup of 16x16 invocations, 4x4 outputs each, K in steps of 16.
// This is the variant for real GPUs, where every loaded element is reused 64 times from
// workgroup memory instead of being fetched again from global memory.

@group(0) @binding(1) var<storage, read> a: array<S>;
@group(0) @binding(2) var<storage, read> b: array<S>;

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
