// Segment pooling (the paper's mean feature per superpixel): the label image is sampled
// at the feature grid with nearest sampling (as the authors' F.interpolate(mode='nearest'):
// source = floor(dst * in / out)), and each cell's feature is added to its segment's sum
// atomically (the accumulation helpers come from pooling_cas.wgsl or pooling_native.wgsl).
// Segments with no cell on the grid are absent (count 0) and their mean is 0, never NaN.

struct Params {
    grid_w: u32,
    grid_h: u32,
    width: u32,
    height: u32,
    dim: u32,
    capacity: u32,
    count_index: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> segments: array<u32>;
@group(0) @binding(2) var<storage, read> features: array<f32>;
@group(0) @binding(4) var<storage, read_write> counts: array<atomic<u32>>;
@group(0) @binding(5) var<storage, read_write> means: array<f32>;
// The frame's segment count at count_index: only those segments are cleared and averaged.
@group(0) @binding(6) var<storage, read> seg_count: array<u32>;

fn live_segments() -> u32 {
    return min(seg_count[p.count_index], p.capacity);
}

@compute @workgroup_size(64, 1, 1)
fn clear(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    let n = live_segments();
    if i < n * p.dim {
        clear_sum(i);
    }
    if i < n {
        atomicStore(&counts[i], 0u);
    }
}

fn cell_segment(cell: u32) -> u32 {
    let gy = cell / p.grid_w;
    let gx = cell % p.grid_w;
    let sy = min(gy * p.height / p.grid_h, p.height - 1u);
    let sx = min(gx * p.width / p.grid_w, p.width - 1u);
    return segments[sy * p.width + sx];
}

@compute @workgroup_size(64, 1, 1)
fn accumulate(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= p.grid_w * p.grid_h * p.dim {
        return;
    }
    let cell = i / p.dim;
    let d = i % p.dim;
    let s = cell_segment(cell);
    if s >= p.capacity {
        return;
    }
    add_to_sum(s * p.dim + d, features[i]);
    if d == 0u {
        atomicAdd(&counts[s], 1u);
    }
}

@compute @workgroup_size(64, 1, 1)
fn finalize(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= live_segments() * p.dim {
        return;
    }
    let n = atomicLoad(&counts[i / p.dim]);
    means[i] = select(0.0, load_sum(i) / f32(n), n > 0u);
}
