// Segment pooling's float accumulation by compare-and-swap on u32 bits: works on every
// adapter (the host picks pooling_native.wgsl where SHADER_FLOAT32_ATOMIC exists).
@group(0) @binding(3) var<storage, read_write> sums: array<atomic<u32>>;

fn add_to_sum(i: u32, v: f32) {
    var old = atomicLoad(&sums[i]);
    loop {
        let r = atomicCompareExchangeWeak(&sums[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged {
            break;
        }
        old = r.old_value;
    }
}

fn load_sum(i: u32) -> f32 {
    return bitcast<f32>(atomicLoad(&sums[i]));
}

fn clear_sum(i: u32) {
    atomicStore(&sums[i], 0u);
}
