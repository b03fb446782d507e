// softmax_rows (attention_split.wgsl, prepended) with one subgroup per row: where every
// subgroup has the same size (lavapipe 8, NVIDIA 32), a workgroup of exactly one subgroup
// reduces with subgroupMax/subgroupAdd, no workgroup memory and no barriers (on lavapipe,
// barriers switch between the workgroup's SIMD groups, which made softmax a quarter of the
// attention time). Its own module, so that adapters without subgroups still compile the rest.
override SUBGROUP: u32 = 8u;

@compute @workgroup_size(SUBGROUP, 1, 1)
fn softmax_rows_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let row = wid.x + wid.y * 65535u;
    if row >= p.tokens {
        return;
    }
    let lid = lid3.x;
    let base = row * p.stride;
    let m = subgroupMax(row_max(base, lid, SUBGROUP));
    let inv = 1.0 / subgroupAdd(row_exp(base, m, lid, SUBGROUP));
    row_probs(base, inv, lid, SUBGROUP);
}
