// Resize the learned M x M position-embedding grid to the input's patch grid the way Meta's
// DINOv2 does: bicubic (a = -0.75), align_corners = false, driven by a scale factor of
// (n + 0.1) / M rather than by the output size, taps clamped at the border. The class
// token's embedding (row 0) is copied. Runs once per input size; the result is cached.

struct Params {
    dim: u32,
    src_grid: u32,   // M
    grid_h: u32,
    grid_w: u32,
    inv_scale_h: f32, // 1 / scale factor, as PyTorch computes it
    inv_scale_w: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;       // (1 + M*M, D)
@group(0) @binding(2) var<storage, read_write> dst: array<f32>; // (1 + gh*gw, D)

const A: f32 = -0.75;

fn cubic_weights(t: f32) -> vec4<f32> {
    // Keys' cubic convolution kernel at distances 1+t, t, 1-t, 2-t.
    let x0 = t + 1.0;
    let x1 = t;
    let x2 = 1.0 - t;
    let x3 = 2.0 - t;
    return vec4<f32>(
        ((A * x0 - 5.0 * A) * x0 + 8.0 * A) * x0 - 4.0 * A,
        ((A + 2.0) * x1 - (A + 3.0)) * x1 * x1 + 1.0,
        ((A + 2.0) * x2 - (A + 3.0)) * x2 * x2 + 1.0,
        ((A * x3 - 5.0 * A) * x3 + 8.0 * A) * x3 - 4.0 * A,
    );
}

fn source_index(inv_scale: f32, out_index: u32, size: u32, t: ptr<function, f32>) -> i32 {
    let real = inv_scale * (f32(out_index) + 0.5) - 0.5;
    let idx = min(i32(floor(real)), i32(size) - 1);
    *t = clamp(real - f32(idx), 0.0, 1.0);
    return idx;
}

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    let rows = 1u + p.grid_h * p.grid_w;
    if i >= rows * p.dim {
        return;
    }
    let row = i / p.dim;
    let d = i % p.dim;
    if row == 0u {
        dst[i] = src[d];
        return;
    }
    let cell = row - 1u;
    var ty: f32;
    var tx: f32;
    let iy = source_index(p.inv_scale_h, cell / p.grid_w, p.src_grid, &ty);
    let ix = source_index(p.inv_scale_w, cell % p.grid_w, p.src_grid, &tx);
    let wy = cubic_weights(ty);
    let wx = cubic_weights(tx);
    let last = i32(p.src_grid) - 1;
    var acc = 0.0;
    for (var a = 0; a < 4; a++) {
        let sy = u32(clamp(iy - 1 + a, 0, last));
        var row_acc = 0.0;
        for (var b = 0; b < 4; b++) {
            let sx = u32(clamp(ix - 1 + b, 0, last));
            row_acc += wx[b] * src[(1u + sy * p.src_grid + sx) * p.dim + d];
        }
        acc += wy[a] * row_acc;
    }
    dst[i] = acc;
}
