//! The whole backbone against Meta's DINOv2 code (fixtures from
//! scripts/make_backbone_fixtures.py), in both weight layouts and both precisions.

mod common;

use std::sync::Arc;

use common::*;
use stepp::features::Backbone;
use stepp::features::cpu;
use stepp::features::ops::AttentionKernel;
use stepp::features::vit::VitWeights;
use stepp::gpu::Precision;
use stepp::nn::matmul::MatmulKernel;
use stepp::npy;
use stepp::weights::seeded;

fn vits14() -> VitWeights {
    let map = seeded::dinov2_state_dict(384, 12, 0, 37, 1);
    VitWeights::from_tensors(&map, None).unwrap()
}

fn reference(name: &str) -> Vec<f32> {
    npy::read_f32(&fixture(&format!("backbone/{name}")))
        .unwrap()
        .1
}

#[test]
fn seeded_weights_config_is_vits14() {
    let w = vits14();
    let c = &w.config;
    assert_eq!(
        (
            c.embed_dim,
            c.depth,
            c.heads,
            c.registers,
            c.mlp_hidden,
            c.pos_grid
        ),
        (384, 12, 6, 0, 1536, 37)
    );
}

#[test]
fn pos_embed_resize_matches_meta() {
    let w = vits14();
    for (h, wd) in [(56, 56), (70, 42), (224, 224)] {
        let got = cpu::resize_pos_embed(&w.pos_embed, 37, 384, h / 14, wd / 14);
        let want = reference(&format!("vits14_seed1_pos_{h}x{wd}.npy"));
        assert_close_f32(&format!("pos embed {h}x{wd}"), &got, &want, 1e-5);
    }
}

#[test]
fn cpu_backbone_matches_meta() {
    let w = vits14();
    for (h, wd) in [(56, 56), (70, 42)] {
        let img = seeded::image_input(h, wd, 1);
        let got = cpu::forward(&w, &img, h, wd);
        let want = reference(&format!("vits14_seed1_{h}x{wd}.npy"));
        assert_cosine(&format!("cpu {h}x{wd}"), &got, &want, 384, 0.99999, 0.99999);
        assert_close_f32(&format!("cpu {h}x{wd}"), &got, &want, 1e-3);
    }
}

#[test]
fn gpu_backbone_matches_meta_f32_and_f16_with_every_kernel_variant() {
    let Some(gpu) = gpu() else { return };
    if !gpu.has_f16() {
        // the f32 half still runs below; the f16 half cannot here
        skip(
            Need::Gpu,
            "the adapter has no SHADER_F16: the f16 half cannot run",
        );
    }
    let w = vits14();
    for matmul in MatmulKernel::ALL {
        for attention in AttentionKernel::ALL {
            let f32_bb =
                Backbone::with_kernels(gpu.clone(), &w, Precision::F32, matmul, attention).unwrap();
            let f16_bb = Backbone::with_kernels(
                gpu.clone(),
                &w,
                gpu.resolve_precision(Precision::F16),
                matmul,
                attention,
            )
            .unwrap();
            for (h, wd) in [(56, 56), (70, 42), (224, 224)] {
                let what = format!("{matmul:?}/{attention:?} {h}x{wd}");
                let img = seeded::image_input(h, wd, 1);
                let want = reference(&format!("vits14_seed1_{h}x{wd}.npy"));
                let got = f32_bb.features(&img, h, wd).unwrap();
                assert_cosine(
                    &format!("gpu f32 {what}"),
                    &got,
                    &want,
                    384,
                    0.99999,
                    0.99999,
                );
                assert_close_f32(&format!("gpu f32 {what}"), &got, &want, 1e-3);
                if f16_bb.precision == Precision::F16 {
                    let got = f16_bb.features(&img, h, wd).unwrap();
                    assert_cosine(&format!("gpu f16 {what}"), &got, &want, 384, 0.999, 0.995);
                }
            }
        }
    }
}

/// The backbone in f16 on cooperative matrices (every linear layer on the coop matmul,
/// attention's q k^T and p v too) against Meta's model, with the f16 tolerances of the
/// other kernels (mean cosine >= 0.999, min >= 0.995); and the coop matmul beside split
/// attention on the plain kernels' path (the linear layers' choice reaching attention).
#[test]
fn gpu_backbone_matches_meta_in_f16_on_coop_matrices() {
    let Some(gpu) = coop_gpu() else { return };
    let w = vits14();
    for (matmul, attention) in [
        (MatmulKernel::Coop, AttentionKernel::Coop),
        (MatmulKernel::Coop, AttentionKernel::Split),
    ] {
        let bb =
            Backbone::with_kernels(gpu.clone(), &w, Precision::F16, matmul, attention).unwrap();
        for (h, wd) in [(56, 56), (70, 42), (224, 224)] {
            let what = format!(
                "gpu f16 {matmul:?}/{attention:?} {} {h}x{wd}",
                gpu.coop().unwrap().describe()
            );
            let img = seeded::image_input(h, wd, 1);
            let want = reference(&format!("vits14_seed1_{h}x{wd}.npy"));
            let got = bb.features(&img, h, wd).unwrap();
            let (mean, min, at) = row_cosines(&got, &want, 384);
            eprintln!("{what}: cosine mean {mean:.6}, min {min:.6} at token {at}");
            assert_cosine(&what, &got, &want, 384, 0.999, 0.995);
            // batched with another image: the per-image qkv products and attention offsets
            // on the coop kernels
            let other = seeded::image_input(h, wd, 2);
            let batched = bb.features_batch(&[&other, &img], h, wd).unwrap();
            assert_cosine(
                &format!("{what} batched"),
                &batched[1],
                &want,
                384,
                0.999,
                0.995,
            );
            assert_cosine(
                &format!("{what} batched vs alone"),
                &batched[1],
                &got,
                384,
                0.9999,
                0.9999,
            );
        }
    }
}

/// Images batched through one plan (frames due together) each get their own features, on
/// every kernel variant and in both precisions: each batched image against itself run
/// alone (f32 to 1e-5 of scale, f16 to cosine 0.9999: the same kernels over the same rows),
/// the first against Meta's model and the second against the CPU twin at the tolerances of
/// the images alone; at a size whose token count needs split attention's padding rows
/// (56x56: 17 tokens) and one that does not (70x42: 16), and three images once.
#[test]
fn batched_images_get_their_own_features_with_every_kernel_variant() {
    let Some(gpu) = gpu() else { return };
    let w = vits14();
    let sizes = [(56, 56), (70, 42)];
    let imgs: Vec<[Vec<f32>; 2]> = sizes
        .iter()
        .map(|&(h, wd)| [1, 2].map(|s| seeded::image_input(h, wd, s)))
        .collect();
    let twins: Vec<Vec<f32>> = sizes
        .iter()
        .zip(&imgs)
        .map(|(&(h, wd), i)| cpu::forward(&w, &i[1], h, wd))
        .collect();
    for matmul in MatmulKernel::ALL {
        for attention in AttentionKernel::ALL {
            for precision in [Precision::F32, gpu.resolve_precision(Precision::F16)] {
                let bb =
                    Backbone::with_kernels(gpu.clone(), &w, precision, matmul, attention).unwrap();
                for (((h, wd), imgs), twin) in sizes.into_iter().zip(&imgs).zip(&twins) {
                    let what = format!("{matmul:?}/{attention:?} {} {h}x{wd}", precision.name());
                    let batched = bb.features_batch(&[&imgs[0], &imgs[1]], h, wd).unwrap();
                    assert_eq!(batched.len(), 2);
                    for (i, (got, img)) in batched.iter().zip(imgs).enumerate() {
                        let alone = bb.features(img, h, wd).unwrap();
                        let what = format!("{what}, image {i} batched vs alone");
                        match precision {
                            Precision::F32 => assert_close_f32(&what, got, &alone, 1e-5),
                            Precision::F16 => {
                                assert_cosine(&what, got, &alone, 384, 0.9999, 0.9999)
                            }
                        }
                    }
                    let meta = reference(&format!("vits14_seed1_{h}x{wd}.npy"));
                    let (mean, min) = match precision {
                        Precision::F32 => (0.99999, 0.99999),
                        Precision::F16 => (0.999, 0.995),
                    };
                    assert_cosine(
                        &format!("{what} vs meta"),
                        &batched[0],
                        &meta,
                        384,
                        mean,
                        min,
                    );
                    assert_cosine(&format!("{what} vs cpu"), &batched[1], twin, 384, mean, min);
                    if precision == Precision::F32 {
                        assert_close_f32(&format!("{what} vs meta"), &batched[0], &meta, 1e-3);
                        assert_close_f32(&format!("{what} vs cpu"), &batched[1], twin, 1e-3);
                    }
                }
            }
        }
    }
    // the register model: class and register tokens per image of the batch
    let w = tiny("model.pth");
    let bb = Backbone::new(gpu.clone(), &w, Precision::F32).unwrap();
    let (h, wd) = (56, 42);
    let (a, b) = (seeded::image_input(h, wd, 7), seeded::image_input(h, wd, 8));
    let batched = bb.features_batch(&[&b, &a, &b], h, wd).unwrap();
    let want = reference(&format!("tiny_reg/out_{h}x{wd}.npy"));
    assert_cosine(
        "register model batched vs meta",
        &batched[1],
        &want,
        64,
        0.99999,
        0.99999,
    );
    assert_close_f32("register model batched vs meta", &batched[1], &want, 1e-3);
    let alone = bb.features(&b, h, wd).unwrap();
    assert_close_f32("register model batched vs alone", &batched[0], &alone, 1e-5);
    assert_close_f32("register model batched vs alone", &batched[2], &alone, 1e-5);
    let err = bb.features_batch(&[], h, wd).unwrap_err().to_string();
    assert!(err.contains("at least one image"), "{err}");
}

#[test]
fn steady_state_frames_create_nothing() {
    if gpu().is_none() {
        return;
    }
    // A device of its own: the counter must not see other tests' buffers.
    let gpu = Arc::new(stepp::gpu::Gpu::new(Default::default()).unwrap());
    let w = VitWeights::load(&fixture("backbone/tiny_reg/model.pth")).unwrap();
    let bb = Backbone::new(gpu.clone(), &w, Precision::F32).unwrap();
    let img = seeded::image_input(56, 42, 7);
    let first = bb.features(&img, 56, 42).unwrap();
    let profiled = bb.profile(&img, 56, 42).unwrap();
    let before = gpu.allocations();
    assert!(before.buffers > 0 && before.pipelines > 0 && before.bind_groups > 0);
    for _ in 0..3 {
        assert_eq!(
            bb.features(&img, 56, 42).unwrap(),
            first,
            "repeated frames must agree exactly"
        );
        // profiled frames too (timestamp query set and resolve buffer kept)
        bb.profile(&img, 56, 42).unwrap();
    }
    assert_eq!(
        gpu.allocations(),
        before,
        "steady-state frames created buffers, pipelines, bind groups or query sets"
    );
    // where the adapter has timestamps, the first profile made its query set
    assert_eq!(before.query_sets, profiled.is_some() as u64, "{before:?}");
}

fn tiny(layout: &str) -> VitWeights {
    VitWeights::load(&fixture(&format!("backbone/tiny_reg/{layout}"))).unwrap()
}

#[test]
fn both_real_layouts_load_the_same_register_model() {
    let meta = tiny("model.pth");
    let hf = tiny("model.safetensors");
    assert_eq!(meta.config, hf.config);
    assert_eq!(meta.config.registers, 2);
    assert_eq!(meta.config.depth, 2);
    assert_eq!(meta.config.pos_grid, 8);
    assert_eq!(
        meta.blocks[1].qkv.weight, hf.blocks[1].qkv.weight,
        "qkv split/merge differs"
    );
    assert_eq!(meta.pos_embed, hf.pos_embed);
    // A folder holding model.safetensors + config.json loads too.
    let dir = VitWeights::load(&fixture("backbone/tiny_reg")).unwrap();
    assert_eq!(dir.config.heads, 1);
}

#[test]
fn register_model_matches_meta_on_cpu_and_gpu_in_both_layouts() {
    let gpu = gpu();
    for layout in ["model.pth", "model.safetensors"] {
        let w = tiny(layout);
        for (h, wd) in [(56, 42), (112, 112)] {
            let img = seeded::image_input(h, wd, 7);
            let want = reference(&format!("tiny_reg/out_{h}x{wd}.npy"));
            let got = cpu::forward(&w, &img, h, wd);
            assert_cosine(
                &format!("cpu {layout} {h}x{wd}"),
                &got,
                &want,
                64,
                0.99999,
                0.99999,
            );
            if let Some(gpu) = &gpu {
                let bb = Backbone::new(Arc::clone(gpu), &w, Precision::F32).unwrap();
                let got = bb.features(&img, h, wd).unwrap();
                assert_cosine(
                    &format!("gpu {layout} {h}x{wd}"),
                    &got,
                    &want,
                    64,
                    0.99999,
                    0.99999,
                );
                assert_close_f32(&format!("gpu {layout} {h}x{wd}"), &got, &want, 1e-3);
            }
        }
    }
}

#[test]
fn sizes_not_divisible_by_14_are_refused() {
    let Some(gpu) = gpu() else { return };
    let w = tiny("model.pth");
    let bb = Backbone::new(gpu, &w, Precision::F32).unwrap();
    let err = bb
        .features(&vec![0.0; 3 * 50 * 56], 50, 56)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("50x56") && err.contains("multiple of the 14"),
        "{err}"
    );
    let err = bb.features(&[0.0; 10], 56, 56).unwrap_err().to_string();
    assert!(err.contains("expected 3x56x56"), "{err}");
    // The largest input the issue names builds within the adapter's limits.
    assert!(bb.plan(1022, 1022).is_ok());
    let mut nan = vec![0.0; 3 * 56 * 56];
    nan[5] = f32::NAN;
    let err = bb.features(&nan, 56, 56).unwrap_err().to_string();
    assert!(err.contains("non-finite"), "{err}");
}
