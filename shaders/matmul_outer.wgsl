// Matmul (see matmul_common.wgsl) in outer-product form, no workgroup memory, for CPU
// adapters. Here B is stored K x N (row k: every output column's weight for input k; the
// backbone uploads its Linear weights transposed for this kernel, attention gives it K^T
// and V as they are), so an invocation's 16 columns are 4 contiguous vec4 and each step
// over K is a broadcast of A's value into 4 vec4 multiply-adds, no horizontal sums. Each
// invocation owns 12 rows x 16 columns (the largest block lavapipe keeps in registers:
// 16 x 16 spilled, and 12 x 16 beat matmul_reg's 16 x 4; the figures are in the book's
// Performance chapter, "Figures behind the code's choices").
// Needs K, lda, a_off, ldb and b_off multiples of 4 and ldb >= N rounded up to 4 (the
// host checks); columns past N are read from the row's padding and never stored.

@group(0) @binding(1) var<storage, read> a: array<vec4<S>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<S>>;

const TM: u32 = 12u; // rows per invocation (16 columns each)

// Which way a workgroup's 32 lanes go. 0: along the columns (12 rows x 512 columns per
// workgroup), so the lanes share A's loads. 1: along the rows (384 rows x 16 columns),
// for N narrower than a SIMD group's columns (a head's 64 in attention's p v), which
// would otherwise leave most lanes of every group idle.
override ROW_LANES: u32 = 0u;

@compute @workgroup_size(32, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let m = min(p.m, rows[0]);
    let blocks = select(gid.xy, gid.yx, ROW_LANES == 1u);
    let col0 = blocks.x * 16u;
    let row0 = blocks.y * TM;
    if row0 >= m || col0 >= p.n {
        return;
    }
    let last_row = m - 1u;
    let last_q = (p.n + 3u) / 4u - 1u;
    let lb = p.ldb / 4u;
    let q0 = p.b_off / 4u + min(col0 / 4u, last_q);
    let q1 = p.b_off / 4u + min(col0 / 4u + 1u, last_q);
    let q2 = p.b_off / 4u + min(col0 / 4u + 2u, last_q);
    let q3 = p.b_off / 4u + min(col0 / 4u + 3u, last_q);
    var ar: array<u32, TM>;
    for (var i = 0u; i < TM; i++) {
        ar[i] = p.a_off / 4u + min(row0 + i, last_row) * (p.lda / 4u);
    }
    var acc: array<array<vec4<f32>, 4>, TM>;
    for (var kk = 0u; kk < p.k / 4u; kk++) {
        var av: array<vec4<f32>, TM>;
        for (var i = 0u; i < TM; i++) {
            av[i] = vec4<f32>(a[ar[i] + kk]);
        }
        for (var r = 0u; r < 4u; r++) {
            let kb = (4u * kk + r) * lb;
            let b0 = vec4<f32>(b[q0 + kb]);
            let b1 = vec4<f32>(b[q1 + kb]);
            let b2 = vec4<f32>(b[q2 + kb]);
            let b3 = vec4<f32>(b[q3 + kb]);
            for (var i = 0u; i < TM; i++) {
                let x = av[i][r];
                acc[i][0] += x * b0;
                acc[i][1] += x * b1;
                acc[i][2] += x * b2;
                acc[i][3] += x * b3;
            }
        }
    }
    for (var i = 0u; i < TM; i++) {
        let row = row0 + i;
        if row >= m {
            break;
        }
        for (var j = 0u; j < 16u; j++) {
            let col = col0 + j;
            if col < p.n {
                epilogue(row, col, acc[i][j / 4u][j % 4u]);
            }
        }
    }
}
