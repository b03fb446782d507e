// Exclusive prefix sum of u32 values in three passes: per-block scans (1024 values per
// workgroup), a scan of the block totals in one workgroup, then adding each block's offset.
// Used to number kept superpixels in raster order.

struct Params {
    n: u32,
    blocks: u32,
    _p0: u32,
    _p1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> values: array<u32>;
@group(0) @binding(2) var<storage, read_write> prefix: array<u32>;
@group(0) @binding(3) var<storage, read_write> block_sums: array<u32>; // blocks + 1 (total last)

const WG: u32 = 256u;
const PER: u32 = 4u;
var<workgroup> partial: array<u32, 256>;

// Inclusive scan of `partial` (Hillis-Steele).
fn scan_partial(lid: u32) {
    for (var off = 1u; off < WG; off <<= 1u) {
        workgroupBarrier();
        let add = select(0u, partial[lid - off], lid >= off);
        workgroupBarrier();
        partial[lid] += add;
    }
    workgroupBarrier();
}

@compute @workgroup_size(256, 1, 1)
fn scan_blocks(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let lid = lid3.x;
    let block = wid.x + wid.y * 65535u;
    let base = block * WG * PER + lid * PER;
    var local: array<u32, 4>;
    var run = 0u;
    for (var j = 0u; j < PER; j++) {
        local[j] = run; // exclusive within the thread's four
        if base + j < p.n {
            run += values[base + j];
        }
    }
    partial[lid] = run;
    scan_partial(lid);
    let before = partial[lid] - run;
    for (var j = 0u; j < PER; j++) {
        if base + j < p.n {
            prefix[base + j] = before + local[j];
        }
    }
    if lid == WG - 1u && block < p.blocks {
        block_sums[block] = partial[lid];
    }
}

@compute @workgroup_size(256, 1, 1)
fn scan_totals(@builtin(local_invocation_id) lid3: vec3<u32>) {
    let lid = lid3.x;
    let per = (p.blocks + WG - 1u) / WG;
    var run = 0u;
    for (var j = 0u; j < per; j++) {
        let b = lid * per + j;
        if b < p.blocks {
            run += block_sums[b];
        }
    }
    partial[lid] = run;
    scan_partial(lid);
    var acc = partial[lid] - run;
    for (var j = 0u; j < per; j++) {
        let b = lid * per + j;
        if b < p.blocks {
            let v = block_sums[b];
            block_sums[b] = acc;
            acc += v;
        }
    }
    if lid == WG - 1u {
        block_sums[p.blocks] = partial[lid];
    }
}

@compute @workgroup_size(256, 1, 1)
fn add_offsets(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let block = wid.x + wid.y * 65535u;
    let base = block * WG * PER + lid3.x * PER;
    for (var j = 0u; j < PER; j++) {
        if base + j < p.n {
            prefix[base + j] += block_sums[block];
        }
    }
}
