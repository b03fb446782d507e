// Connectivity enforcement on the GPU, fast_slic's rule (twin: segments::cpu::connectivity):
// union-find over 4-neighbours with equal raw labels, roots = each component's first pixel
// in raster order; components under min_size take the segment of the pixel left of (or in
// the first column, above) their first pixel; kept components are numbered in raster order
// of their first pixel through a prefix sum (scan.wgsl).

struct Params {
    width: u32,
    height: u32,
    min_size: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> raw: array<u32>;
@group(0) @binding(2) var<storage, read_write> parent: array<atomic<u32>>;
@group(0) @binding(3) var<storage, read_write> size: array<atomic<u32>>;
@group(0) @binding(4) var<storage, read_write> kept_root: array<u32>;
@group(0) @binding(5) var<storage, read_write> kept_flag: array<u32>;

fn find(start: u32) -> u32 {
    var r = start;
    var up = atomicLoad(&parent[r]);
    while up != r {
        r = up;
        up = atomicLoad(&parent[r]);
    }
    return r;
}

// Link the two trees, the larger root under the smaller (Playne & Hawick's union-find).
fn unite(pa: u32, pb: u32) {
    var a = find(pa);
    var b = find(pb);
    loop {
        if a == b {
            return;
        }
        if a < b {
            let t = a;
            a = b;
            b = t;
        }
        let old = atomicMin(&parent[a], b);
        if old == a {
            return;
        }
        a = find(old);
        b = find(b);
    }
}

@compute @workgroup_size(64, 1, 1)
fn init(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i < p.width * p.height {
        atomicStore(&parent[i], i);
        atomicStore(&size[i], 0u);
    }
}

@compute @workgroup_size(64, 1, 1)
fn merge(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= p.width * p.height {
        return;
    }
    let x = i % p.width;
    if x > 0u && raw[i - 1u] == raw[i] {
        unite(i, i - 1u);
    }
    if i >= p.width && raw[i - p.width] == raw[i] {
        unite(i, i - p.width);
    }
}

@compute @workgroup_size(64, 1, 1)
fn flatten(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= p.width * p.height {
        return;
    }
    let r = find(i);
    atomicStore(&parent[i], r);
    atomicAdd(&size[r], 1u);
}

@compute @workgroup_size(64, 1, 1)
fn resolve(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= p.width * p.height {
        return;
    }
    var r = atomicLoad(&parent[i]);
    // Each step moves to a component whose first pixel comes earlier: it terminates.
    loop {
        if r == 0u || atomicLoad(&size[r]) >= p.min_size {
            break;
        }
        let nb = select(r - p.width, r - 1u, r % p.width > 0u);
        r = atomicLoad(&parent[nb]);
    }
    kept_root[i] = r;
    kept_flag[i] = select(0u, 1u, r == i);
}

@group(0) @binding(6) var<storage, read> rank: array<u32>;
@group(0) @binding(7) var<storage, read_write> segments: array<u32>;

@compute @workgroup_size(64, 1, 1)
fn relabel(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i < p.width * p.height {
        segments[i] = rank[kept_root[i]];
    }
}
