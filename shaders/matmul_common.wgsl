// Shared by the matmul kernels (prepended to matmul_reg, matmul_tiled and matmul_outer):
// C[c_off + (row + c_row_offset) * ldc + col] = epilogue(alpha * A[row] . B[col] (+ bias)),
// where B is a PyTorch Linear weight (out, in), so both operands are contiguous along K
// (matmul_outer alone reads B transposed, K x N).

struct Params {
    m: u32,
    n: u32,
    k: u32,
    // first row of C written (lets the patch embedding land after the class/register tokens)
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
@group(0) @binding(3) var<storage, read> bias: array<S>;
@group(0) @binding(4) var<storage, read> gamma: array<S>;
@group(0) @binding(5) var<storage, read_write> c: array<O>;
// rows[0] caps M at run time: the number of superpixels is only known on the GPU.
@group(0) @binding(6) var<storage, read> rows: array<u32>;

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
