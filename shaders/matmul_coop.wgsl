// Matmul (see matmul_common.wgsl) on cooperative matrices ("tensor cores"): a workgroup of
// WG invocations (the adapter's largest subgroup size) owns a BM x BN block of C as 2 x 2
// accumulator tiles of COOP x COOP. The prelude (shaders.rs, from the adapter's reported
// shapes) sets COOP (8 or 16), the accumulator type ACC (f32 where the adapter multiplies
// f16 into f32, else f16) and the tile types CoopA, CoopB, CoopC: one source for every shape.
//
// A and B go through workgroup memory as f16: there the block's rows past M and K past the
// end become zeros, any stride or offset can be read (attention's per-head slices, K = 588
// of the patch embedding), and B can come in either layout (B_KN). The accumulators come
// back through workgroup memory too, so that the epilogue (bias, GELU, LayerScale +
// residual, the output type) is the other kernels' own, element by element.
//
// The workgroup is one subgroup only where the driver runs it at the largest size. Where it
// picks a smaller one (adapters whose subgroup sizes range, min < max), the workgroup is
// several subgroups, and a cooperative matrix belongs to one of them: each accumulator tile
// is owned by one subgroup (tile t by subgroup t mod num_subgroups), which alone multiplies
// into it and stores it, so no two subgroups ever write the same workgroup memory (with one
// subgroup it owns all four; past four subgroups the rest only stage A and B).
//
// Cooperative operations must be reached by the whole subgroup: the loops around them run on
// uniform values (the shape), the ownership tests on the subgroup's id (uniform within the
// subgroup, which naga's workgroup-level uniformity analysis cannot see: hence the
// diagnostic filter on `main`), and the per-invocation loops hold only plain loads/stores.
@group(0) @binding(1) var<storage, read> a: array<S>;
@group(0) @binding(2) var<storage, read> b: array<S>;

// Invocations per workgroup: the adapter's largest subgroup size (the host sets it).
override WG: u32 = 32u;
// 0: B is N x K (a Linear weight, or k for q k^T); 1: B is K x N (v for p v).
override B_KN: u32 = 0u;
// Tests only (1): C receives, instead of the product, how many accumulator tiles the
// workgroup's subgroups stored (4 when each tile is stored once), so that a workgroup of
// several subgroups can be seen to write each tile once.
override COUNT_STORES: u32 = 0u;

const BM: u32 = 2u * COOP;
const BN: u32 = 2u * COOP;
// K per staging step: two tiles' worth, so each barrier pair feeds 8 multiply-adds.
const BK: u32 = 2u * COOP;

var<workgroup> a_sh: array<f16, BM * BK>; // row-major, row stride BK
var<workgroup> b_sh: array<f16, BK * BN>; // k-major: row kk holds the block's BN columns
var<workgroup> c_sh: array<ACC, BM * BN>; // row-major, row stride BN
var<workgroup> stores: atomic<u32>; // COUNT_STORES only

fn load_a(row: u32, kk: u32, m: u32) -> f16 {
    if row < m && kk < p.k {
        return f16(a[p.a_off + row * p.lda + kk]);
    }
    return 0.0h;
}

fn load_b(col: u32, kk: u32) -> f16 {
    if col < p.n && kk < p.k {
        if B_KN == 1u {
            return f16(b[p.b_off + kk * p.ldb + col]);
        }
        return f16(b[p.b_off + col * p.ldb + kk]);
    }
    return 0.0h;
}

@diagnostic(off, derivative_uniformity)
@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_id) sg: u32,
    @builtin(num_subgroups) ns: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let m = min(p.m, rows[0]);
    let row0 = wid.y * BM;
    let col0 = wid.x * BN;
    // tile t (row-major in the block: 00, 01, 10, 11) belongs to subgroup t mod ns
    let own00 = sg == 0u;
    let own01 = sg == 1u % ns;
    let own10 = sg == 2u % ns;
    let own11 = sg == 3u % ns;
    if COUNT_STORES == 1u {
        if lid == 0u {
            atomicStore(&stores, 0u);
        }
        workgroupBarrier();
    }
    var c00 = CoopC();
    var c01 = CoopC();
    var c10 = CoopC();
    var c11 = CoopC();
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        // Consecutive invocations read consecutive addresses: along K for A and for an
        // N x K B, along N for a K x N B.
        for (var i = lid; i < BM * BK; i += WG) {
            a_sh[i] = load_a(row0 + i / BK, k0 + i % BK, m);
        }
        for (var i = lid; i < BK * BN; i += WG) {
            if B_KN == 1u {
                b_sh[i] = load_b(col0 + i % BN, k0 + i / BN);
            } else {
                let col = i / BK;
                let kk = i % BK;
                b_sh[kk * BN + col] = load_b(col0 + col, k0 + kk);
            }
        }
        workgroupBarrier();
        for (var ks = 0u; ks < BK; ks += COOP) {
            // loads only read workgroup memory: every subgroup may take them
            let a0 = coopLoadT<CoopA>(&a_sh[ks], BK);
            let a1 = coopLoadT<CoopA>(&a_sh[COOP * BK + ks], BK);
            let b0 = coopLoadT<CoopB>(&b_sh[ks * BN], BN);
            let b1 = coopLoadT<CoopB>(&b_sh[ks * BN + COOP], BN);
            if own00 {
                c00 = coopMultiplyAdd(a0, b0, c00);
            }
            if own01 {
                c01 = coopMultiplyAdd(a0, b1, c01);
            }
            if own10 {
                c10 = coopMultiplyAdd(a1, b0, c10);
            }
            if own11 {
                c11 = coopMultiplyAdd(a1, b1, c11);
            }
        }
        workgroupBarrier();
    }
    if own00 {
        coopStoreT(c00, &c_sh[0], BN);
    }
    if own01 {
        coopStoreT(c01, &c_sh[COOP], BN);
    }
    if own10 {
        coopStoreT(c10, &c_sh[COOP * BN], BN);
    }
    if own11 {
        coopStoreT(c11, &c_sh[COOP * BN + COOP], BN);
    }
    if COUNT_STORES == 1u && lane == 0u {
        atomicAdd(&stores, u32(own00) + u32(own01) + u32(own10) + u32(own11));
    }
    workgroupBarrier();
    for (var i = lid; i < BM * BN; i += WG) {
        let row = row0 + i / BN;
        let col = col0 + i % BN;
        if row < m && col < p.n {
            if COUNT_STORES == 1u {
                epilogue(row, col, f32(atomicLoad(&stores)));
            } else {
                epilogue(row, col, f32(c_sh[i]));
            }
        }
    }
}
