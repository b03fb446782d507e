// The autoencoder's reconstruction error: per row (segment), the mean over the feature
// dimensions of (x - x')^2, for the rows the frame has (its segment count, read on the GPU).

struct Params {
    dim: u32,
    capacity: u32,
    count_index: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> recon: array<f32>;
@group(0) @binding(3) var<storage, read> rows: array<u32>;
@group(0) @binding(4) var<storage, read_write> errors: array<f32>;

// One invocation per row. No workgroup barriers, so the many idle invocations past the
// frame's segment count (the buffers are sized for the most segments a frame can have)
// cost nothing.
@compute @workgroup_size(64, 1, 1)
fn reconstruction_error(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = flat_id(gid, nwg);
    if s >= min(rows[p.count_index], p.capacity) {
        return;
    }
    var acc = 0.0;
    for (var d = 0u; d < p.dim; d++) {
        let e = x[s * p.dim + d] - recon[s * p.dim + d];
        acc += e * e;
    }
    errors[s] = acc / f32(p.dim);
}
