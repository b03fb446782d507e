// From reconstruction errors (the autoencoder's, shaders/reconstruction_error.wgsl) to the
// cost image: their normalisation into a cost per segment (modes: 0 paper, 1 upstream,
// 2 calibrated; see src/cost), and painting the segment costs onto the camera-resolution
// image (nearest or bilinear).

struct Params {
    dim: u32,
    capacity: u32,
    count_index: u32,
    mode: u32,
    cap: f32,
    cutoff: f32,
    clamp_max: f32,
    absent_cost: f32,
    mean: f32,
    spread: f32,     // k x std of the training errors (calibrated)
    width: u32,      // label image
    height: u32,
    out_w: u32,
    out_h: u32,
    bilinear: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(3) var<storage, read> counts: array<u32>;
@group(0) @binding(4) var<storage, read> seg_count: array<u32>;
@group(0) @binding(5) var<storage, read> errors: array<f32>;
@group(0) @binding(6) var<storage, read_write> seg_cost: array<f32>;
@group(0) @binding(7) var<storage, read> segments: array<u32>;
@group(0) @binding(8) var<storage, read_write> cost_image: array<f32>;

fn segment_total() -> u32 {
    return min(seg_count[p.count_index], p.capacity);
}

var<workgroup> lo: array<f32, 256>;
var<workgroup> hi: array<f32, 256>;

// The authors give absent segments a loss of 1.0 before their per-frame normalisation.
fn upstream_loss(s: u32) -> f32 {
    return min(select(1.0, errors[s], counts[s] > 0u), p.cap);
}

@compute @workgroup_size(256, 1, 1)
fn segment_cost(@builtin(local_invocation_id) lid3: vec3<u32>) {
    let lid = lid3.x;
    let n = segment_total();
    var mn = 3.0e38;
    var mx = -3.0e38;
    for (var s = lid; s < n; s += 256u) {
        let v = upstream_loss(s);
        mn = min(mn, v);
        mx = max(mx, v);
    }
    lo[lid] = mn;
    hi[lid] = mx;
    workgroupBarrier();
    for (var off = 128u; off > 0u; off >>= 1u) {
        if lid < off {
            lo[lid] = min(lo[lid], lo[lid + off]);
            hi[lid] = max(hi[lid], hi[lid + off]);
        }
        workgroupBarrier();
    }
    let frame_min = lo[0];
    let range = hi[0] - lo[0];
    for (var s = lid; s < n; s += 256u) {
        var c: f32;
        if p.mode == 1u {
            let v = select(0.0, (upstream_loss(s) - frame_min) / range, range > 0.0);
            c = min(v * p.cutoff, p.clamp_max);
        } else if counts[s] == 0u {
            c = p.absent_cost;
        } else if p.mode == 2u {
            c = clamp((errors[s] - p.mean) / p.spread, 0.0, 1.0);
        } else {
            c = min(errors[s], p.cap) / p.cap;
        }
        seg_cost[s] = c;
    }
}

fn cost_at(x: u32, y: u32) -> f32 {
    return seg_cost[segments[min(y, p.height - 1u) * p.width + min(x, p.width - 1u)]];
}

@compute @workgroup_size(64, 1, 1)
fn paint(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= p.out_w * p.out_h {
        return;
    }
    let ox = i % p.out_w;
    let oy = i / p.out_w;
    if p.bilinear == 0u {
        // nearest, as cv2.INTER_NEAREST: floor(dst * in / out)
        cost_image[i] = cost_at(ox * p.width / p.out_w, oy * p.height / p.out_h);
        return;
    }
    // bilinear with half-pixel centres
    let fx = clamp((f32(ox) + 0.5) * f32(p.width) / f32(p.out_w) - 0.5, 0.0, f32(p.width - 1u));
    let fy = clamp((f32(oy) + 0.5) * f32(p.height) / f32(p.out_h) - 0.5, 0.0, f32(p.height - 1u));
    let x0 = u32(floor(fx));
    let y0 = u32(floor(fy));
    let tx = fx - f32(x0);
    let ty = fy - f32(y0);
    let top = mix(cost_at(x0, y0), cost_at(x0 + 1u, y0), tx);
    let bottom = mix(cost_at(x0, y0 + 1u), cost_at(x0 + 1u, y0 + 1u), tx);
    cost_image[i] = mix(top, bottom, ty);
}
