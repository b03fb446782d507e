// Segment pooling's float accumulation with native f32 atomics (SHADER_FLOAT32_ATOMIC).
@group(0) @binding(3) var<storage, read_write> sums: array<atomic<f32>>;

fn add_to_sum(i: u32, v: f32) {
    atomicAdd(&sums[i], v);
}

fn load_sum(i: u32) -> f32 {
    return atomicLoad(&sums[i]);
}

fn clear_sum(i: u32) {
    atomicStore(&sums[i], 0.0);
}
