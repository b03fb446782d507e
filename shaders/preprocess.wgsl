// The camera image on the GPU: 8-bit RGB in (a quarter of the bytes of the f32 input),
// resized to S x S exactly as cv2.resize(INTER_LINEAR) on uint8 does it and as the CPU
// twin (src/features/preprocess.rs) computes it: the host's per-column and per-row taps
// (first source index and 11-bit weights), the horizontal pass in fixed point, OpenCV's
// vertical step (16-bit high multiplies, a rounding shift), all in integers. The
// normalisation (v / 255 - mean) / std comes from a host table of 3 x 256 floats, so the
// backbone's input is bit-identical to the twin's, and SLIC's packed RGB is written from
// the same resized pixels.

struct Params {
    src_w: u32,
    src_h: u32,
    dst_w: u32,
    dst_h: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> camera: array<u32>;     // RGB bytes, 4 per word
@group(0) @binding(2) var<storage, read> taps: array<i32>;       // (s, w0, w1) per column, then per row
@group(0) @binding(3) var<storage, read> norm: array<f32>;       // 3 x 256
@group(0) @binding(4) var<storage, read_write> input: array<f32>; // (3, S, S)
@group(0) @binding(5) var<storage, read_write> rgb: array<u32>;   // r | g << 8 | b << 16

fn byte_at(i: u32) -> i32 {
    return i32((camera[i / 4u] >> (8u * (i % 4u))) & 0xffu);
}

// One source row's horizontal pass at output column x, channel c (value x 2^11).
fn horizontal(row: u32, s: u32, s1: u32, w0: i32, w1: i32, c: u32) -> i32 {
    let base = row * p.src_w * 3u;
    return byte_at(base + s * 3u + c) * w0 + byte_at(base + s1 * 3u + c) * w1;
}

@compute @workgroup_size(64, 1, 1)
fn resize_normalize(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_id(gid, nwg);
    let n = p.dst_w * p.dst_h;
    if i >= n {
        return;
    }
    let x = i % p.dst_w;
    let y = i / p.dst_w;
    let sx = u32(taps[3u * x]);
    let sx1 = min(sx + 1u, p.src_w - 1u);
    let wx0 = taps[3u * x + 1u];
    let wx1 = taps[3u * x + 2u];
    let ty = 3u * (p.dst_w + y);
    let sy = u32(taps[ty]);
    let sy1 = min(sy + 1u, p.src_h - 1u);
    let b0 = taps[ty + 1u];
    let b1 = taps[ty + 2u];
    var packed = 0u;
    for (var c = 0u; c < 3u; c++) {
        let r0 = horizontal(sy, sx, sx1, wx0, wx1, c);
        let r1 = horizontal(sy1, sx, sx1, wx0, wx1, c);
        let v = u32(clamp((((b0 * (r0 >> 4u)) >> 16u) + ((b1 * (r1 >> 4u)) >> 16u) + 2) >> 2u, 0, 255));
        packed |= v << (8u * c);
        input[c * n + i] = norm[c * 256u + v];
    }
    rgb[i] = packed;
}
