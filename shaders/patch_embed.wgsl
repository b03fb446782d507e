// Patch embedding, step 1 of 2: unfold the normalised (3, H, W) image into one row of
// 3*P*P values per P x P patch (im2col), in the order of the conv weight (c, ky, kx), so the
// 14x14 stride-14 convolution becomes one matmul against the (D, 3*P*P) weight.

struct Params {
    height: u32,
    width: u32,
    patch_size: u32,
    grid_w: u32,
    patches: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> image: array<f32>;
@group(0) @binding(2) var<storage, read_write> cols: array<S>;

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let pp = p.patch_size * p.patch_size;
    let row_len = 3u * pp;
    let i = flat_id(gid, nwg);
    if i >= p.patches * row_len {
        return;
    }
    let patch_index = i / row_len;
    let r = i % row_len;
    let c = r / pp;
    let ky = (r % pp) / p.patch_size;
    let kx = r % p.patch_size;
    let y = (patch_index / p.grid_w) * p.patch_size + ky;
    let x = (patch_index % p.grid_w) * p.patch_size + kx;
    cols[i] = S(image[(c * p.height + y) * p.width + x]);
}
