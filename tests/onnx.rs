//! The ONNX path: the exported graph run by ONNX Runtime agrees with Meta's model and
//! with the engine's other backends. Skipped, saying why, where ONNX Runtime is absent.

mod common;

use std::sync::Arc;

use common::*;
use stepp::backend::{self, BackendKind};
use stepp::features::vit::VitWeights;
use stepp::gpu::Precision;
use stepp::npy;
use stepp::onnx::runtime::{self, OrtBackbone};
use stepp::weights::seeded;

fn ort_available() -> bool {
    match runtime::find_library() {
        Ok(_) => true,
        Err(e) => {
            common::skip(common::Need::OnnxRuntime, &e.to_string());
            false
        }
    }
}

#[test]
fn exported_register_model_matches_meta_in_onnx_runtime() {
    if !ort_available() {
        return;
    }
    let w = VitWeights::load(&fixture("backbone/tiny_reg/model.pth")).unwrap();
    for (h, wd) in [(56, 42), (112, 112)] {
        let want = npy::read_f32(&fixture(&format!("backbone/tiny_reg/out_{h}x{wd}.npy")))
            .unwrap()
            .1;
        let img = seeded::image_input(h, wd, 7);
        let ort = OrtBackbone::new(&w, h, wd, Precision::F32, 2).unwrap();
        let got = ort.features(&img).unwrap();
        assert_cosine(&format!("onnx {h}x{wd}"), &got, &want, 64, 0.99999, 0.9999);
        assert_close_f32(&format!("onnx {h}x{wd}"), &got, &want, 1e-3);
        // f16 weights in the file
        let ort16 = OrtBackbone::new(&w, h, wd, Precision::F16, 2).unwrap();
        assert_cosine(
            &format!("onnx f16 weights {h}x{wd}"),
            &ort16.features(&img).unwrap(),
            &want,
            64,
            0.999,
            0.995,
        );
    }
}

/// A batch through one ONNX Runtime session (the exported graph with B in place of 1, the
/// class and register tokens repeated per image): each image's features are those it gets
/// alone (to 1e-5 of scale) and Meta's model's; a session refuses a batch of another size.
#[test]
fn a_batched_session_gives_each_image_its_own_features() {
    if !ort_available() {
        return;
    }
    let w = VitWeights::load(&fixture("backbone/tiny_reg/model.pth")).unwrap();
    let (h, wd) = (56, 42);
    let want = npy::read_f32(&fixture(&format!("backbone/tiny_reg/out_{h}x{wd}.npy")))
        .unwrap()
        .1;
    let (a, b) = (seeded::image_input(h, wd, 7), seeded::image_input(h, wd, 8));
    let alone = OrtBackbone::new(&w, h, wd, Precision::F32, 2).unwrap();
    let batched = OrtBackbone::batched(&w, (h, wd), Precision::F32, 2, 2).unwrap();
    let got = batched.features_batch(&[&b, &a]).unwrap();
    assert_eq!(got.len(), 2);
    assert_cosine("onnx batched vs meta", &got[1], &want, 64, 0.99999, 0.9999);
    assert_close_f32("onnx batched vs meta", &got[1], &want, 1e-3);
    assert_close_f32(
        "onnx batched vs alone",
        &got[0],
        &alone.features(&b).unwrap(),
        1e-5,
    );
    assert_close_f32(
        "onnx batched vs alone",
        &got[1],
        &alone.features(&a).unwrap(),
        1e-5,
    );
    let err = batched.features(&a).unwrap_err().to_string();
    assert!(err.contains("2 image(s) at a time, got 1"), "{err}");
    // the host backend's batched call: a session of its own per batch size
    let host = backend::HostBackbone::new(BackendKind::Onnx, Arc::new(w), Precision::F32).unwrap();
    let via_host = host.features_batch(&[&b, &a], h, wd).unwrap();
    assert_close_f32("host backend batched", &via_host[1], &got[1], 1e-6);
}

#[test]
fn all_three_backends_agree_on_vits14() {
    if !ort_available() {
        return;
    }
    let w = Arc::new(
        VitWeights::from_tensors(&seeded::dinov2_state_dict(384, 12, 0, 37, 1), None).unwrap(),
    );
    let (h, wd) = (70, 42);
    let img = seeded::image_input(h, wd, 1);
    let want = npy::read_f32(&fixture("backbone/vits14_seed1_70x42.npy"))
        .unwrap()
        .1;
    let gpu = || Ok(gpu().expect("wgpu backend needs an adapter"));
    let onnx = backend::features(BackendKind::Onnx, &w, Precision::F32, gpu, &img, h, wd).unwrap();
    let cpu = backend::features(BackendKind::Cpu, &w, Precision::F32, gpu, &img, h, wd).unwrap();
    assert_cosine("onnx vs meta", &onnx, &want, 384, 0.9999, 0.9999);
    assert_cosine("onnx vs cpu", &onnx, &cpu, 384, 0.9999, 0.9999);
    if common::gpu().is_some() {
        let wgpu32 =
            backend::features(BackendKind::Wgpu, &w, Precision::F32, gpu, &img, h, wd).unwrap();
        assert_cosine("wgpu f32 vs onnx", &wgpu32, &onnx, 384, 0.9999, 0.9999);
        let wgpu16 =
            backend::features(BackendKind::Wgpu, &w, Precision::F16, gpu, &img, h, wd).unwrap();
        assert_cosine("wgpu f16 vs onnx", &wgpu16, &onnx, 384, 0.999, 0.995);
    }
}

#[test]
fn onnx_file_is_written_and_loads() {
    if !ort_available() {
        return;
    }
    let w = VitWeights::load(&fixture("backbone/tiny_reg/model.safetensors")).unwrap();
    let path = std::env::temp_dir().join(format!("stepp-{}-tiny.onnx", std::process::id()));
    stepp::onnx::export::write(&path, &w, 56, 56, Precision::F32).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let ort = OrtBackbone::from_model(&bytes, 64, 56, 56, 1).unwrap();
    assert_eq!(
        ort.features(&seeded::image_input(56, 56, 3)).unwrap().len(),
        16 * 64
    );
    let err = ort.features(&[0.0; 5]).unwrap_err().to_string();
    assert!(err.contains("expected 3x56x56"), "{err}");
}
