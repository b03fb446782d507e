// Shared helpers, prepended to every kernel after the element aliases.

// erf by Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7), so GELU is the exact erf form
// Meta's model uses, not the tanh approximation.
fn erf_approx(x: f32) -> f32 {
    let ax = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * ax);
    let poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    let y = 1.0 - poly * exp(-ax * ax);
    return select(-y, y, x >= 0.0);
}

fn gelu_erf(x: f32) -> f32 {
    return 0.5 * x * (1.0 + erf_approx(x * 0.70710678118654752));
}

// Flat index of a 1-D dispatch of 64-wide workgroups that the host split over x and y
// (Gpu::groups_1d) to stay under the per-dimension workgroup limit.
fn flat_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}
