// C[M,N] = epilogue(A[M,K] . B[N,K]^T + bias[N]), register-blocked, no workgroup memory.
// B is a PyTorch Linear weight (out, in), so both operands are contiguous along K.
// Each invocation owns a TM x TN block; on CPU adapters (lavapipe) this beats tiling
// through workgroup memory, which there is just more memory traffic.
// The host prepends the element aliases: S (activations/weights) and O (output).

struct Params {
    m: u32,
    n: u32,
    k: u32,
    // first row of C written (lets the patch embedding land after the class/register tokens)
    c_row_offset: u32,
}

// 0: bias, 1: bias + exact GELU, 2: C = C + gamma * (acc + bias) (LayerScale + residual)
override EPILOGUE: u32 = 0u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<S>;
@group(0) @binding(2) var<storage, read> b: array<S>;
@group(0) @binding(3) var<storage, read> bias: array<S>;
@group(0) @binding(4) var<storage, read> gamma: array<S>;
@group(0) @binding(5) var<storage, read_write> c: array<O>;

const TM: u32 = 8u;
const TN: u32 = 8u;

fn epilogue(row: u32, col: u32, acc: f32) {
    let v = acc + f32(bias[col]);
    let idx = (row + p.c_row_offset) * p.n + col;
    if EPILOGUE == 1u {
        c[idx] = O(gelu_erf(v));
    } else if EPILOGUE == 2u {
        c[idx] = O(f32(c[idx]) + f32(gamma[col]) * v);
    } else {
        c[idx] = O(v);
    }
}

@compute @workgroup_size(8, 8, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col0 = gid.x * TN;
    let row0 = gid.y * TM;
    if row0 >= p.m || col0 >= p.n {
        return;
    }
    // Clamp rows/cols so loads stay in bounds; the duplicated lanes are not stored.
    var arow: array<u32, TM>;
    var brow: array<u32, TN>;
    for (var i = 0u; i < TM; i++) {
        arow[i] = min(row0 + i, p.m - 1u) * p.k;
    }
    for (var j = 0u; j < TN; j++) {
        brow[j] = min(col0 + j, p.n - 1u) * p.k;
    }
    var acc: array<array<f32, TN>, TM>;
    let k4 = p.k & ~3u;
    for (var kk = 0u; kk < k4; kk += 4u) {
        var av: array<vec4<f32>, TM>;
        for (var i = 0u; i < TM; i++) {
            let o = arow[i] + kk;
            av[i] = vec4<f32>(f32(a[o]), f32(a[o + 1u]), f32(a[o + 2u]), f32(a[o + 3u]));
        }
        for (var j = 0u; j < TN; j++) {
            let o = brow[j] + kk;
            let bv = vec4<f32>(f32(b[o]), f32(b[o + 1u]), f32(b[o + 2u]), f32(b[o + 3u]));
            for (var i = 0u; i < TM; i++) {
                acc[i][j] += dot(av[i], bv);
            }
        }
    }
    for (var kk = k4; kk < p.k; kk++) {
        for (var j = 0u; j < TN; j++) {
            let bv = f32(b[brow[j] + kk]);
            for (var i = 0u; i < TM; i++) {
                acc[i][j] += f32(a[arow[i] + kk]) * bv;
            }
        }
    }
    for (var i = 0u; i < TM; i++) {
        let row = row0 + i;
        if row >= p.m {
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
