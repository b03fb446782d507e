// Matmul (see matmul_common.wgsl), register-blocked, no workgroup memory. Operands are
// read as vec4 (the host only picks this kernel when K, strides and offsets are multiples of 4).
// Each invocation owns TM rows x TN columns. On CPU adapters (lavapipe) invocations are
// SIMD lanes: the lanes of a row of the workgroup share A's rows (one broadcast load) and
// gather B, so a tall TM amortises the gathers; workgroup memory there is only extra copies.

@group(0) @binding(1) var<storage, read> a: array<vec4<S>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<S>>;

const TM: u32 = 16u;
const TN: u32 = 4u;

@compute @workgroup_size(16, 4, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let m = min(p.m, rows[0]);
    let col0 = gid.x * TN;
    let row0 = gid.y * TM;
    if row0 >= m || col0 >= p.n {
        return;
    }
    let k4 = p.k / 4u;
    // Rows/cols past the edge are clamped for loading and never stored.
    let last_row = m - 1u;
    let last_col = p.n - 1u;
    // vec4 indices (the host guarantees lda, ldb, a_off, b_off are multiples of 4)
    let la = p.lda / 4u;
    let lb = p.ldb / 4u;
    let a0 = p.a_off / 4u;
    let b0i = p.b_off / 4u + min(col0, last_col) * lb;
    let b1i = p.b_off / 4u + min(col0 + 1u, last_col) * lb;
    let b2i = p.b_off / 4u + min(col0 + 2u, last_col) * lb;
    let b3i = p.b_off / 4u + min(col0 + 3u, last_col) * lb;
    var acc: array<vec4<f32>, TM>; // acc[i][j]: row row0 + i, column col0 + j
    for (var kk = 0u; kk < k4; kk++) {
        let b0 = vec4<f32>(b[b0i + kk]);
        let b1 = vec4<f32>(b[b1i + kk]);
        let b2 = vec4<f32>(b[b2i + kk]);
        let b3 = vec4<f32>(b[b3i + kk]);
        for (var i = 0u; i < TM; i++) {
            let av = vec4<f32>(a[a0 + min(row0 + i, last_row) * la + kk]);
            acc[i] += vec4<f32>(dot(av, b0), dot(av, b1), dot(av, b2), dot(av, b3));
        }
    }
    for (var i = 0u; i < TM; i++) {
        let row = row0 + i;
        if row >= m {
            break;
        }
        for (var j = 0u; j < TN; j++) {
            let col = col0 + j;
            if col < p.n {
                epilogue(row, col, acc[i][j]);
            }
        }
    }
}
