// GPU SLIC, step by step as fast_slic 0.4.0 does it (see src/segments/cpu.rs, its twin):
// fixed-point CIELAB, integer cluster centres, each centre claiming its (2S+1)^2 window
// by an atomic minimum over (distance << 16 | cluster), centres updated from exact integer
// sums. Integer arithmetic throughout, so the result does not depend on atomic order.
//
// Two assignment kernels compute the same minimum. `assign` (the window pass): a workgroup
// per centre walks its window, atomicMin per pixel. `assign_gather` (gSLICr's shape): the
// centres are first binned by position into S x S cells (`bin_centers`); then each pixel
// scans the centres of its 3x3 neighbouring cells and writes its own winner, no atomics.
// A centre whose window holds the pixel (|dy|, |dx| <= S) always sits in one of those
// nine cells, so both kernels see the same candidates and give identical labels.

struct Params {
    width: u32,
    height: u32,
    clusters: u32,
    step: i32,   // S
    bins_x: u32, // centre bins per row, (width - 1) / S + 1
    bins_y: u32,
    _p0: u32,
    _p1: u32,
}

struct Center {
    y: i32,
    x: i32,
    l: i32,
    a: i32,
    b: i32,
    _p0: i32,
    _p1: i32,
    _p2: i32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> rgb: array<u32>;          // r | g << 8 | b << 16
@group(0) @binding(2) var<storage, read> tables: array<i32>;       // gamma[256], lab[8193], matrix[9]
@group(0) @binding(3) var<storage, read_write> lab: array<u32>;    // L | a << 10 | b << 21
@group(0) @binding(4) var<storage, read_write> centers: array<Center>;
@group(0) @binding(5) var<storage, read> spatial: array<u32>;      // by |dy| + |dx|
@group(0) @binding(6) var<storage, read_write> best: array<atomic<u32>>;
@group(0) @binding(7) var<storage, read_write> sums: array<atomic<u32>>; // 6 per cluster
@group(0) @binding(8) var<storage, read_write> labels: array<u32>;
// The centre bins: count[nb] | start[nb + 1] | slot[K] | order[K], nb = bins_x * bins_y.
@group(0) @binding(9) var<storage, read_write> bins: array<atomic<u32>>;

const LAB_OFFSET: u32 = 256u;
const MATRIX_OFFSET: u32 = 8449u; // 256 + 8193

fn unpack(v: u32) -> vec3<i32> {
    return vec3<i32>(i32(v & 0x3ffu), i32((v >> 10u) & 0x7ffu), i32(v >> 21u));
}

@compute @workgroup_size(64, 1, 1)
fn to_lab(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= p.width * p.height {
        return;
    }
    let c = rgb[i];
    let sr = tables[c & 0xffu];
    let sg = tables[(c >> 8u) & 0xffu];
    let sb = tables[(c >> 16u) & 0xffu];
    let m = MATRIX_OFFSET;
    let x = (tables[m] * sr + tables[m + 1u] * sg + tables[m + 2u] * sb) >> 16u;
    let y = (tables[m + 3u] * sr + tables[m + 4u] * sg + tables[m + 5u] * sb) >> 16u;
    let z = (tables[m + 6u] * sr + tables[m + 7u] * sg + tables[m + 8u] * sb) >> 16u;
    let fx = tables[LAB_OFFSET + u32(x)];
    let fy = tables[LAB_OFFSET + u32(y)];
    let fz = tables[LAB_OFFSET + u32(z)];
    let l = u32(116 * fy - (16 << 13u)) >> 10u;
    let a = u32(500 * (fx - fy) + (128 << 13u)) >> 10u;
    let b = u32(200 * (fy - fz) + (128 << 13u)) >> 10u;
    lab[i] = l | (a << 10u) | (b << 21u);
}

@compute @workgroup_size(64, 1, 1)
fn clear_best(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i < p.width * p.height {
        atomicStore(&best[i], 0xffffffffu);
    }
    if i < p.clusters * 6u {
        atomicStore(&sums[i], 0u);
    }
}

// One workgroup per cluster, walking its window.
@compute @workgroup_size(64, 1, 1)
fn assign(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let k = wid.x + wid.y * 65535u;
    if k >= p.clusters {
        return;
    }
    let c = centers[k];
    let side = u32(2 * p.step + 1);
    for (var e = lid.x; e < side * side; e += 64u) {
        let dy = i32(e / side) - p.step;
        let dx = i32(e % side) - p.step;
        let y = c.y + dy;
        let x = c.x + dx;
        if y < 0 || y >= i32(p.height) || x < 0 || x >= i32(p.width) {
            continue;
        }
        let i = u32(y) * p.width + u32(x);
        let v = unpack(lab[i]);
        let dist = u32(abs(v.x - c.l) + abs(v.y - c.a) + abs(v.z - c.b)) + spatial[u32(abs(dy) + abs(dx))];
        atomicMin(&best[i], (dist << 16u) | k);
    }
}

@compute @workgroup_size(64, 1, 1)
fn accumulate(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= p.width * p.height {
        return;
    }
    let b = atomicLoad(&best[i]);
    if b == 0xffffffffu {
        return;
    }
    let k = b & 0xffffu;
    let v = unpack(lab[i]);
    atomicAdd(&sums[k * 6u], i / p.width);
    atomicAdd(&sums[k * 6u + 1u], i % p.width);
    atomicAdd(&sums[k * 6u + 2u], u32(v.x));
    atomicAdd(&sums[k * 6u + 3u], u32(v.y));
    atomicAdd(&sums[k * 6u + 4u], u32(v.z));
    atomicAdd(&sums[k * 6u + 5u], 1u);
}

fn round_div(v: u32, n: u32) -> i32 {
    return i32((v + n / 2u) / n);
}

@compute @workgroup_size(64, 1, 1)
fn update_centers(@builtin(global_invocation_id) gid: vec3<u32>) {
    let k = gid.x;
    if k >= p.clusters {
        return;
    }
    let n = atomicLoad(&sums[k * 6u + 5u]);
    if n == 0u {
        return;
    }
    var c = centers[k];
    c.y = round_div(atomicLoad(&sums[k * 6u]), n);
    c.x = round_div(atomicLoad(&sums[k * 6u + 1u]), n);
    c.l = round_div(atomicLoad(&sums[k * 6u + 2u]), n);
    c.a = round_div(atomicLoad(&sums[k * 6u + 3u]), n);
    c.b = round_div(atomicLoad(&sums[k * 6u + 4u]), n);
    centers[k] = c;
}

@compute @workgroup_size(64, 1, 1)
fn write_labels(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= p.width * p.height {
        return;
    }
    let b = atomicLoad(&best[i]);
    labels[i] = select(b & 0xffffu, 0xffffu, b == 0xffffffffu);
}

// Colour of the seeds: the host writes the seed positions, the colours come from the image.
@compute @workgroup_size(64, 1, 1)
fn seed_colors(@builtin(global_invocation_id) gid: vec3<u32>) {
    let k = gid.x;
    if k >= p.clusters {
        return;
    }
    var c = centers[k];
    let v = unpack(lab[u32(c.y) * p.width + u32(c.x)]);
    c.l = v.x;
    c.a = v.y;
    c.b = v.z;
    centers[k] = c;
}

fn bin_of(c: Center) -> u32 {
    return u32(c.y / p.step) * p.bins_x + u32(c.x / p.step);
}

// One workgroup: counting sort of the centres by bin. The order inside a bin is whatever
// the atomics give; the pixels' minimum does not depend on it.
@compute @workgroup_size(256, 1, 1)
fn bin_centers(@builtin(local_invocation_id) lid: vec3<u32>) {
    let nb = p.bins_x * p.bins_y;
    let start = nb;
    let slot = 2u * nb + 1u;
    let order = slot + p.clusters;
    for (var b = lid.x; b < nb; b += 256u) {
        atomicStore(&bins[b], 0u);
    }
    storageBarrier();
    workgroupBarrier();
    for (var k = lid.x; k < p.clusters; k += 256u) {
        atomicStore(&bins[slot + k], atomicAdd(&bins[bin_of(centers[k])], 1u));
    }
    storageBarrier();
    workgroupBarrier();
    if lid.x == 0u {
        var total = 0u;
        for (var b = 0u; b < nb; b++) {
            atomicStore(&bins[start + b], total);
            total += atomicLoad(&bins[b]);
        }
        atomicStore(&bins[start + nb], total);
    }
    storageBarrier();
    workgroupBarrier();
    for (var k = lid.x; k < p.clusters; k += 256u) {
        let at = atomicLoad(&bins[start + bin_of(centers[k])]) + atomicLoad(&bins[slot + k]);
        atomicStore(&bins[order + at], k);
    }
}

// One invocation per pixel: the nearest centre among those of the 3x3 neighbouring bins.
@compute @workgroup_size(64, 1, 1)
fn assign_gather(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    if i >= p.width * p.height {
        return;
    }
    let nb = p.bins_x * p.bins_y;
    let start = nb;
    let order = 2u * nb + 1u + p.clusters;
    let y = i32(i / p.width);
    let x = i32(i % p.width);
    let v = unpack(lab[i]);
    let by = y / p.step;
    let bx = x / p.step;
    var winner = 0xffffffffu;
    for (var gy = max(by - 1, 0); gy <= min(by + 1, i32(p.bins_y) - 1); gy++) {
        for (var gx = max(bx - 1, 0); gx <= min(bx + 1, i32(p.bins_x) - 1); gx++) {
            let b = u32(gy) * p.bins_x + u32(gx);
            let end = atomicLoad(&bins[start + b + 1u]);
            for (var j = atomicLoad(&bins[start + b]); j < end; j++) {
                let k = atomicLoad(&bins[order + j]);
                let c = centers[k];
                let dy = abs(y - c.y);
                let dx = abs(x - c.x);
                if dy <= p.step && dx <= p.step {
                    let dist = u32(abs(v.x - c.l) + abs(v.y - c.a) + abs(v.z - c.b)) + spatial[u32(dy + dx)];
                    winner = min(winner, (dist << 16u) | k);
                }
            }
        }
    }
    atomicStore(&best[i], winner);
}
