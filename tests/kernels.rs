//! Each backbone kernel against its CPU twin, in f32 and f16, on small shapes that do not
//! divide the tile sizes.

mod common;

use common::*;
use stepp::features::cpu;
use stepp::features::ops;
use stepp::gpu::{Elem, Gpu};
use stepp::nn::Epilogue;
use stepp::nn::matmul::{self, MatmulIo, MatmulKernel, MatmulOp, MatmulShape};

fn f16_round(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect()
}

/// f32 must match to relative 1e-5; f16 storage is judged by cosine and scaled max error.
fn check(what: &str, elem: Elem, got: &[f32], want: &[f32], dim: usize) {
    match elem {
        Elem::F32 => assert_close_f32(what, got, want, 1e-5),
        Elem::F16 => {
            assert_cosine(what, got, want, dim, 0.9995, 0.999);
            assert_close_f32(what, got, want, 1e-2);
        }
    }
}

#[test]
fn matmul_kernels_match_cpu() {
    let Some(gpu) = gpu() else { return };
    for kernel in MatmulKernel::ALL {
        for elem in [Elem::F32, Elem::F16] {
            // K = 1, 13: the register kernel falls back to tiled; 68, 588, 384: vec4 path.
            // The outer kernel takes the shapes with K and N in multiples of 4 (partial
            // blocks of its 12 rows x 16 columns included) and refuses the others.
            for (m, n, k) in [
                (1, 1, 1),
                (37, 70, 13),
                (65, 130, 68),
                (130, 64, 588),
                (33, 37, 384),
                (45, 100, 68),
                (13, 36, 384),
                // the outer kernel's lanes along the rows (N < 128) over two workgroups
                // of 384 rows, and along the columns over two of 512
                (400, 64, 68),
                (14, 520, 8),
            ] {
                if kernel == MatmulKernel::Outer && (k % 4 != 0 || n % 4 != 0) {
                    continue;
                }
                for epi in [
                    Epilogue::Bias,
                    Epilogue::BiasGelu,
                    Epilogue::Residual,
                    Epilogue::BiasRelu,
                ] {
                    run_matmul(&gpu, kernel, elem, epi, m, n, k);
                }
            }
        }
    }
}

#[test]
fn the_outer_matmul_refuses_shapes_it_cannot_read() {
    let Some(gpu) = gpu() else { return };
    let buf = gpu.upload("t", &[0.0f32; 64]);
    let err = matmul::matmul(
        &gpu,
        MatmulOp {
            kernel: MatmulKernel::Outer,
            storage: Elem::F32,
            output: Elem::F32,
            epilogue: Epilogue::Bias,
            shape: MatmulShape::dense_for(MatmulKernel::Outer, 3, 5, 13),
        },
        &MatmulIo {
            a: &buf,
            b: &buf,
            bias: &buf,
            gamma: &buf,
            c: &buf,
        },
    )
    .err()
    .expect("an unaligned shape is refused")
    .to_string();
    assert!(err.contains("multiples of 4"), "{err}");
}

fn run_matmul(
    gpu: &Gpu,
    kernel: MatmulKernel,
    elem: Elem,
    epi: Epilogue,
    m: usize,
    n: usize,
    k: usize,
) {
    let seed = (m * 1000 + n * 10 + k) as u64;
    let mut a = random(m * k, seed, 1.0);
    let mut b = random(n * k, seed + 1, 1.0 / (k as f32).sqrt());
    let mut bias = random(n, seed + 2, 0.5);
    let mut gamma = random(n, seed + 3, 1.0);
    if elem == Elem::F16 {
        // The twin sees the same rounded operands the GPU stores.
        for v in [&mut a, &mut b, &mut bias, &mut gamma] {
            *v = f16_round(v);
        }
    }
    let off = 2;
    let c0 = random((m + off) * n, seed + 4, 1.0);
    let out_elem = if epi == Epilogue::Residual {
        Elem::F32
    } else {
        elem
    };
    let mut want = if out_elem == Elem::F16 {
        f16_round(&c0)
    } else {
        c0.clone()
    };
    stepp::nn::cpu::matmul(
        &a,
        &b,
        &bias,
        &gamma,
        &mut want,
        &MatmulShape::new(m, n, k).row_offset(off),
        epi,
    );

    let up = |v: &[f32]| gpu.upload_elems("t", v, elem);
    // B as the kernel reads it: N x K, or K x N for the outer kernel.
    let b_gpu = if kernel.b_is_k_by_n() {
        matmul::transpose(&b, n, k)
    } else {
        b.clone()
    };
    let (ga, gb, gbias, ggamma) = (up(&a), up(&b_gpu), up(&bias), up(&gamma));
    let gc = gpu.upload_elems("c", &c0, out_elem);
    let step = matmul::matmul(
        gpu,
        MatmulOp {
            kernel,
            storage: elem,
            output: out_elem,
            epilogue: epi,
            shape: MatmulShape::dense_for(kernel, m, n, k).row_offset(off),
        },
        &MatmulIo {
            a: &ga,
            b: &gb,
            bias: &gbias,
            gamma: &ggamma,
            c: &gc,
        },
    )
    .unwrap();
    gpu.run("matmul test", &[step]).unwrap();
    let got = gpu.read_elems(&gc, (m + off) * n, out_elem).unwrap();
    let what = format!("matmul {kernel:?} {elem:?} {epi:?} {m}x{n}x{k}");
    check(&what, elem, &got, &want, n);
    // Rows before the offset are untouched.
    let untouched = if out_elem == Elem::F16 {
        f16_round(&c0[..off * n])
    } else {
        c0[..off * n].to_vec()
    };
    assert_eq!(
        &got[..off * n],
        &untouched[..],
        "{what}: wrote outside its rows"
    );
}

/// Unit roundoff of f16 (2^-11): the precision the cooperative tiles hold their inputs in.
const U16: f32 = 1.0 / 2048.0;

/// The cooperative-matrix matmul against the twin on every tile shape the adapter offers
/// (lavapipe 26: 8x8x8 into f32 and into f16), f16 storage, every epilogue, B in both
/// layouts, on shapes that cut its 2 x 2-tile blocks in M, N and K (K = 588 of the patch
/// embedding, 13 and 1 below one tile).
///
/// The twin multiplies the same f16-rounded operands, whose products are exact in f32, so
/// what is left is the accumulation and the output's rounding. Into f32: the f16 output's
/// rounding, and a tolerance of 2 u (u = 2^-11) of the output's scale. Into f16 every
/// partial sum is rounded too: K roundings of sums no larger than the scale, which grow as
/// a random walk, so 2 u + sqrt(K) u of the scale.
#[test]
fn coop_matmul_matches_cpu() {
    let Some(gpu) = coop_gpu() else { return };
    for &coop in gpu.coop_shapes() {
        for (m, n, k) in [
            (1, 1, 1),
            (37, 70, 13),
            (16, 16, 16),
            (65, 130, 68),
            (130, 64, 588),
            (33, 37, 384),
        ] {
            for b_k_by_n in [false, true] {
                for epi in [
                    Epilogue::Bias,
                    Epilogue::BiasGelu,
                    Epilogue::Residual,
                    Epilogue::BiasRelu,
                ] {
                    let tol = match coop.acc {
                        Elem::F32 => 2.0 * U16,
                        Elem::F16 => (2.0 + (k as f32).sqrt()) * U16,
                    };
                    let run = matmul::CoopRun::default();
                    run_coop_matmul(&gpu, (coop, run), (m, n, k), b_k_by_n, epi, tol);
                }
            }
        }
    }
}

/// Where the driver runs a cooperative-matrix workgroup as several subgroups (an adapter
/// whose subgroups can come smaller than its largest size, which sizes the workgroup), each
/// accumulator tile is multiplied and stored by one of them. Workgroups of 2, 4 and 8
/// subgroups (8: more than the 4 tiles) give the twin's products, and each workgroup stores
/// its 4 tiles 4 times, not once per subgroup (several subgroups storing the same tiles
/// write the same workgroup memory at once).
#[test]
fn coop_matmul_shares_its_tiles_between_subgroups() {
    let Some(gpu) = coop_gpu() else { return };
    let coop = gpu.coop().unwrap();
    let tol = match coop.acc {
        Elem::F32 => 2.0 * U16,
        Elem::F16 => (2.0 + 45f32.sqrt()) * U16,
    };
    for subgroups in [1, 2, 4, 8] {
        for b_k_by_n in [false, true] {
            let run = matmul::CoopRun {
                subgroups,
                count_stores: false,
            };
            let shape = (37, 70, 45);
            run_coop_matmul(&gpu, (coop, run), shape, b_k_by_n, Epilogue::Bias, tol);
        }
        let (m, n, k) = (37, 70, 45);
        let zeros = |len: usize| gpu.upload_elems("zeros", &vec![0.0; len], Elem::F16);
        let (a, b, bias) = (zeros(m * k), zeros(n * k), zeros(n));
        let c = gpu.storage_buffer("stores", (m * n * 4) as u64);
        let op = MatmulOp {
            kernel: MatmulKernel::Coop,
            storage: Elem::F16,
            output: Elem::F32,
            epilogue: Epilogue::Bias,
            shape: MatmulShape::new(m, n, k),
        };
        let io = MatmulIo {
            a: &a,
            b: &b,
            bias: &bias,
            gamma: &bias,
            c: &c,
        };
        let run = matmul::CoopRun {
            subgroups,
            count_stores: true,
        };
        let step = matmul::matmul_coop_with(&gpu, op, &io, coop, run).unwrap();
        gpu.run("coop store count", &[step]).unwrap();
        let stores = gpu.read_elems(&c, m * n, Elem::F32).unwrap();
        assert!(
            stores.iter().all(|&s| s == 4.0),
            "workgroups of {subgroups} subgroups of {}: tile stores per workgroup {:?}, want 4 \
             (each tile stored by one subgroup)",
            gpu.coop_invocations(),
            stores.iter().fold(vec![], |mut v: Vec<f32>, &s| {
                if !v.contains(&s) {
                    v.push(s)
                }
                v
            })
        );
    }
}

fn run_coop_matmul(
    gpu: &Gpu,
    (coop, run): (stepp::gpu::CoopShape, matmul::CoopRun),
    (m, n, k): (usize, usize, usize),
    b_k_by_n: bool,
    epi: Epilogue,
    tol: f32,
) {
    let seed = (m * 1000 + n * 10 + k) as u64;
    let a = f16_round(&random(m * k, seed, 1.0));
    let b = f16_round(&random(n * k, seed + 1, 1.0 / (k as f32).sqrt()));
    let bias = f16_round(&random(n, seed + 2, 0.5));
    let gamma = f16_round(&random(n, seed + 3, 1.0));
    let off = 2;
    let c0 = random((m + off) * n, seed + 4, 1.0);
    let out_elem = if epi == Epilogue::Residual {
        Elem::F32
    } else {
        Elem::F16
    };
    let c0 = if out_elem == Elem::F16 {
        f16_round(&c0)
    } else {
        c0
    };
    let mut want = c0.clone();
    let shape = MatmulShape::new(m, n, k).row_offset(off);
    stepp::nn::cpu::matmul(&a, &b, &bias, &gamma, &mut want, &shape, epi);
    let up = |v: &[f32]| gpu.upload_elems("t", v, Elem::F16);
    let b_gpu = if b_k_by_n {
        matmul::transpose(&b, n, k)
    } else {
        b.clone()
    };
    let (ga, gb, gbias, ggamma) = (up(&a), up(&b_gpu), up(&bias), up(&gamma));
    let gc = gpu.upload_elems("c", &c0, out_elem);
    let shape = MatmulShape {
        ldb: if b_k_by_n { n } else { k },
        b_k_by_n,
        ..shape
    };
    let op = MatmulOp {
        kernel: MatmulKernel::Coop,
        storage: Elem::F16,
        output: out_elem,
        epilogue: epi,
        shape,
    };
    let io = MatmulIo {
        a: &ga,
        b: &gb,
        bias: &gbias,
        gamma: &ggamma,
        c: &gc,
    };
    let step = matmul::matmul_coop_with(gpu, op, &io, coop, run).unwrap();
    gpu.run("coop matmul test", &[step]).unwrap();
    let got = gpu.read_elems(&gc, (m + off) * n, out_elem).unwrap();
    let what = format!(
        "coop matmul {} ({} subgroups) {epi:?} {m}x{n}x{k} B {}",
        coop.describe(),
        run.subgroups,
        if b_k_by_n { "K x N" } else { "N x K" }
    );
    assert_eq!(
        &got[..off * n],
        &c0[..off * n],
        "{what}: wrote outside its rows"
    );
    let (e, i) = rel_max_err(&got, &want);
    assert!(
        e <= tol,
        "{what}: max error {e:.3e} of scale > {tol:.2e} (f16-derived), worst at row {} col {}: \
         got {} want {}",
        i / n - off,
        i % n,
        got[i],
        want[i]
    );
}

/// The coop kernel runs only on a shape the adapter has, and `matmul` picks that shape
/// itself (the best: f32 accumulation where offered), so both give the same numbers.
#[test]
fn coop_matmul_takes_the_adapters_best_shape() {
    let Some(gpu) = coop_gpu() else { return };
    let (m, n, k) = (20, 24, 40);
    let a = gpu.upload_elems("a", &random(m * k, 1, 1.0), Elem::F16);
    let b = gpu.upload_elems("b", &random(n * k, 2, 0.2), Elem::F16);
    let bias = gpu.upload_elems("bias", &random(n, 3, 0.5), Elem::F16);
    // `matmul`'s own pick of the shape (None), or `matmul_coop` on the one given
    let step = |c: &wgpu::Buffer, shape: Option<stepp::gpu::CoopShape>| {
        let op = MatmulOp {
            kernel: MatmulKernel::Coop,
            storage: Elem::F16,
            output: Elem::F32,
            epilogue: Epilogue::Bias,
            shape: MatmulShape::new(m, n, k),
        };
        let io = MatmulIo {
            a: &a,
            b: &b,
            bias: &bias,
            gamma: &bias,
            c,
        };
        match shape {
            None => matmul::matmul(&gpu, op, &io),
            Some(shape) => matmul::matmul_coop(&gpu, op, &io, shape),
        }
    };
    let out = |c: &wgpu::Buffer, shape| {
        gpu.run("coop", &[step(c, shape).unwrap()]).unwrap();
        gpu.read_elems(c, m * n, Elem::F32).unwrap()
    };
    let (c1, c2) = (
        gpu.storage_buffer("c1", (m * n * 4) as u64),
        gpu.storage_buffer("c2", (m * n * 4) as u64),
    );
    assert_eq!(out(&c1, None), out(&c2, gpu.coop()));
    let sizes: Vec<u32> = gpu.coop_shapes().iter().map(|c| c.size).collect();
    let absent = stepp::gpu::CoopShape {
        size: if sizes.contains(&16) { 8 } else { 16 },
        acc: Elem::F16,
    };
    if !gpu.coop_shapes().contains(&absent) {
        let err = step(&c1, Some(absent)).err().unwrap();
        assert!(err.to_string().contains(&absent.describe()), "{err}");
    }
}

/// Split attention with q k^T and p v on cooperative matrices (k and v read where they lie
/// in qkv, no transposes), both softmaxes, against the twin; f16 storage.
#[test]
fn coop_split_attention_matches_cpu() {
    let Some(gpu) = coop_gpu() else { return };
    let elem = Elem::F16;
    for (tokens, heads) in [(1, 1), (17, 6), (33, 2), (130, 1)] {
        let dim = heads * 64;
        let qkv = f16_round(&random(
            tokens * 3 * dim,
            tokens as u64 * 7 + heads as u64,
            2.5,
        ));
        let want = cpu::attention(&qkv, tokens, dim);
        let mut padded = qkv.clone();
        padded.resize(ops::SplitScratch::qkv_rows(tokens) * 3 * dim, 0.0);
        let gq = gpu.upload_elems("qkv", &padded, elem);
        let go = gpu.storage_buffer("out", (tokens * dim * 2) as u64);
        let scratch = ops::SplitScratch::new(&gpu, elem, tokens);
        let matmul = ops::AttentionKernel::Coop
            .split_matmul(MatmulKernel::Outer)
            .unwrap();
        assert_eq!(matmul, MatmulKernel::Coop);
        for subgroup in [None, ops::fixed_subgroup(&gpu)] {
            let steps = ops::attention_split(
                &gpu,
                (matmul, subgroup),
                elem,
                (tokens, dim),
                &gq,
                &go,
                &scratch,
            )
            .unwrap();
            assert!(
                steps
                    .iter()
                    .all(|s| s.label != "attention k^T" && s.label != "attention v^T"),
                "the coop kernel reads k and v in place"
            );
            gpu.run("coop split attention test", &steps).unwrap();
            let got = gpu.read_elems(&go, tokens * dim, elem).unwrap();
            check(
                &format!("coop split attention subgroup {subgroup:?} T={tokens} H={heads}"),
                elem,
                &got,
                &want,
                64,
            );
        }
    }
}

#[test]
fn layernorm_matches_cpu() {
    let Some(gpu) = gpu() else { return };
    for elem in [Elem::F32, Elem::F16] {
        for (rows, dim, skip) in [(1, 64, 0), (19, 384, 3), (5, 100, 1)] {
            let x: Vec<f32> = random(rows * dim, rows as u64, 3.0)
                .iter()
                .map(|v| v + 1.5)
                .collect();
            let mut w: Vec<f32> = random(dim, 9, 0.3).iter().map(|v| v + 1.0).collect();
            let mut b = random(dim, 10, 0.2);
            if elem == Elem::F16 {
                w = f16_round(&w);
                b = f16_round(&b);
            }
            let want = cpu::layernorm(&x[skip * dim..], &w, &b, rows - skip, dim, 1e-6);
            let gx = gpu.upload("x", &x);
            let (gw, gb) = (
                gpu.upload_elems("w", &w, elem),
                gpu.upload_elems("b", &b, elem),
            );
            let gy = gpu.storage_buffer("y", ((rows - skip) * dim * 4) as u64);
            let step = ops::layernorm(
                &gpu,
                ops::LayerNormOp {
                    storage: elem,
                    output: elem,
                    rows: rows - skip,
                    dim,
                    in_row_offset: skip,
                    eps: 1e-6,
                },
                &gx,
                (&gw, &gb),
                &gy,
            )
            .unwrap();
            gpu.run("layernorm test", &[step]).unwrap();
            let got = gpu.read_elems(&gy, (rows - skip) * dim, elem).unwrap();
            check(
                &format!("layernorm {elem:?} {rows}x{dim}"),
                elem,
                &got,
                &want,
                dim,
            );
        }
    }
}

#[test]
fn attention_matches_cpu() {
    let Some(gpu) = gpu() else { return };
    for elem in [Elem::F32, Elem::F16] {
        // token counts below, at and across the 32-key and 64-query tiles
        for (tokens, heads) in [(1, 1), (17, 6), (33, 2), (130, 1)] {
            let dim = heads * 64;
            // std ~1.5 q/k entries: peaked attention, so a wrong softmax cannot hide
            let mut qkv = random(tokens * 3 * dim, tokens as u64 * 7 + heads as u64, 2.5);
            if elem == Elem::F16 {
                qkv = f16_round(&qkv);
            }
            let want = cpu::attention(&qkv, tokens, dim);
            // Token rows padded to 4 with zeros, as split attention reads them.
            let mut padded = qkv.clone();
            padded.resize(ops::SplitScratch::qkv_rows(tokens) * 3 * dim, 0.0);
            let gq = gpu.upload_elems("qkv", &padded, elem);
            let go = gpu.storage_buffer("out", (tokens * dim * elem.bytes() as usize) as u64);
            let step = ops::attention(&gpu, elem, tokens, dim, &gq, &go).unwrap();
            gpu.run("attention test", &[step]).unwrap();
            let got = gpu.read_elems(&go, tokens * dim, elem).unwrap();
            check(
                &format!("attention {elem:?} T={tokens} H={heads}"),
                elem,
                &got,
                &want,
                64,
            );
            // Split attention with every matmul kernel, and both softmaxes: a workgroup of
            // 64 per row, and one subgroup per row where the adapter has a fixed size.
            let scratch = ops::SplitScratch::new(&gpu, elem, tokens);
            for kernel in MatmulKernel::ALL {
                for subgroup in [None, ops::fixed_subgroup(&gpu)] {
                    let steps = ops::attention_split(
                        &gpu,
                        (kernel, subgroup),
                        elem,
                        (tokens, dim),
                        &gq,
                        &go,
                        &scratch,
                    )
                    .unwrap();
                    gpu.run("split attention test", &steps).unwrap();
                    let got = gpu.read_elems(&go, tokens * dim, elem).unwrap();
                    check(
                        &format!(
                            "split attention {kernel:?} subgroup {subgroup:?} {elem:?} T={tokens} H={heads}"
                        ),
                        elem,
                        &got,
                        &want,
                        64,
                    );
                }
            }
        }
    }
}

#[test]
fn split_attention_refuses_an_unpadded_qkv() {
    let Some(gpu) = gpu() else { return };
    let (tokens, dim) = (17, 64);
    let qkv = gpu.storage_buffer("qkv", (tokens * 3 * dim * 4) as u64);
    let out = gpu.storage_buffer("out", (tokens * dim * 4) as u64);
    let scratch = ops::SplitScratch::new(&gpu, Elem::F32, tokens);
    let err = ops::attention_split(
        &gpu,
        (MatmulKernel::Outer, None),
        Elem::F32,
        (tokens, dim),
        &qkv,
        &out,
        &scratch,
    )
    .err()
    .expect("a qkv buffer without padding rows is refused")
    .to_string();
    assert!(err.contains("20 rows"), "{err}");
}

#[test]
fn patch_columns_match_cpu() {
    let Some(gpu) = gpu() else { return };
    for elem in [Elem::F32, Elem::F16] {
        for (h, w) in [(14, 14), (42, 70)] {
            let img = random(3 * h * w, (h * w) as u64, 2.0);
            let want = cpu::patch_columns(&img, h, w);
            let gi = gpu.upload("img", &img);
            let gc = gpu.storage_buffer("cols", (want.len() * 4) as u64);
            let step = ops::patch_columns(&gpu, elem, h, w, &gi, &gc).unwrap();
            gpu.run("im2col test", &[step]).unwrap();
            let got = gpu.read_elems(&gc, want.len(), elem).unwrap();
            let want = if elem == Elem::F16 {
                f16_round(&want)
            } else {
                want
            };
            assert_eq!(got, want, "patch columns {elem:?} {h}x{w}");
        }
    }
}

#[test]
fn pos_embed_resize_matches_cpu() {
    let Some(gpu) = gpu() else { return };
    for (m, gh, gw) in [(37, 4, 4), (37, 5, 3), (37, 50, 50), (8, 3, 11)] {
        let dim = 64;
        let pos = random((1 + m * m) * dim, m as u64, 0.5);
        let want = cpu::resize_pos_embed(&pos, m, dim, gh, gw);
        let gp = gpu.upload("pos", &pos);
        let gd = gpu.storage_buffer("dst", (want.len() * 4) as u64);
        let step = ops::resize_pos_embed(&gpu, dim, m, gh, gw, &gp, &gd).unwrap();
        gpu.run("pos test", &[step]).unwrap();
        let got = gpu.read_elems(&gd, want.len(), Elem::F32).unwrap();
        assert_close_f32(&format!("pos embed {m}->{gh}x{gw}"), &got, &want, 1e-5);
    }
}

#[test]
fn gelu_twin_is_exact_erf_gelu() {
    // x * Phi(x) from Python's math.erf; the tanh form differs by up to 4e-4 here.
    for (x, want) in [
        (-3.0f32, -0.004_049_694),
        (-1.0, -0.15865525),
        (0.5, 0.34573123),
        (2.0, 1.954_499_7),
    ] {
        assert!(
            (stepp::nn::cpu::gelu(x) - want).abs() < 3e-7,
            "gelu({x}) = {} want {want}",
            stepp::nn::cpu::gelu(x)
        );
    }
}
