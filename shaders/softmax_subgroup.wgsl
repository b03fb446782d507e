// softmax_rows (attention_split.wgsl, prepended) with one subgroup per row: where every
// subgroup has the same size (lavapipe 8, NVIDIA 32), a workgroup of exactly one subgroup
// reduces with subgroupMax/subgroupAdd, no workgroup memory and no barriers (on lavapipe,
// barriers switch between the workgroup's SIMD groups, which made softmax a quarter of the
// attention time). Its own module, so that adapters without subgroups still compile the rest.
//
// Two passes over the row instead of three: the first finds its maximum and its sum
// together (each lane keeps a running maximum and rescales its sum when that grows, once
// per 4 elements), the second writes the probabilities. The scores are read twice and
// written never (the three-pass form read them three times and wrote exp back in place).
override SUBGROUP: u32 = 8u;
// Rows per workgroup, one after another (ops::SOFTMAX_ROWS says why).
override ROWS: u32 = 4u;

const LOWEST: f32 = -3.0e38;

@compute @workgroup_size(SUBGROUP, 1, 1)
fn softmax_rows_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let lid = lid3.x;
    let n = SUBGROUP;
    let last = p.tokens - 1u;
    for (var r = 0u; r < ROWS; r++) {
        let row = (wid.x + wid.y * 65535u) * ROWS + r;
        if row >= p.tokens {
            return;
        }
        let base = row * p.stride;
        // Elements j, j + n, j + 2n, j + 3n: the subgroup reads 4n consecutive scores per
        // step; those past the last token count as LOWEST (exp gives 0).
        var m = LOWEST;
        var s = 0.0;
        for (var j = lid; j < p.tokens; j += 4u * n) {
            let x0 = scores[base + j];
            let x1 = select(LOWEST, scores[base + min(j + n, last)], j + n < p.tokens);
            let x2 = select(LOWEST, scores[base + min(j + 2u * n, last)], j + 2u * n < p.tokens);
            let x3 = select(LOWEST, scores[base + min(j + 3u * n, last)], j + 3u * n < p.tokens);
            let mb = max(m, max(max(x0, x1), max(x2, x3)));
            s = s * exp(m - mb) + exp(x0 - mb) + exp(x1 - mb) + exp(x2 - mb) + exp(x3 - mb);
            m = mb;
        }
        // A lane that saw no element keeps (LOWEST, 0), which adds 0 here.
        let mr = subgroupMax(m);
        let inv = 1.0 / subgroupAdd(s * exp(m - mr));
        // In pairs (one 32-bit store for two f16; stride is a multiple of 4).
        for (var j2 = lid; j2 < p.stride / 2u; j2 += n) {
            let j = 2u * j2;
            let x = vec2<f32>(scores[base + min(j, last)], scores[base + min(j + 1u, last)]);
            store_probs(base, j2, exp(x - vec2<f32>(mr)) * inv);
        }
    }
}
