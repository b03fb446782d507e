//! The `stepp` binary: outputs that match the library, and bad input that fails with a
//! one-sentence error, a non-zero exit and no output file.

mod common;

use std::path::PathBuf;
use std::process::Command;

use common::*;
use stepp::npy;

fn stepp(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_stepp"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout),
    )
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stepp-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn features_from_a_preprocessed_input_match_meta() {
    if gpu().is_none() {
        return;
    }
    let input = scratch("x.npy");
    npy::write_f32(
        &input,
        &[1, 3, 56, 42],
        &stepp::weights::seeded::image_input(56, 42, 7),
    )
    .unwrap();
    let out = scratch("f.npy");
    let weights = fixture("backbone/tiny_reg/model.safetensors");
    let (ok, log) = stepp(&[
        "features",
        "--preprocessed",
        input.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "--precision",
        "f32",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{log}");
    let (shape, got) = npy::read_f32(&out).unwrap();
    assert_eq!(shape, vec![4, 3, 64]);
    let (_, want) = npy::read_f32(&fixture("backbone/tiny_reg/out_56x42.npy")).unwrap();
    assert_cosine("cli features", &got, &want, 64, 0.99999, 0.99999);
}

#[test]
fn score_matches_pytorch() {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/weights/stepp-upstream");
    let ckpt = dir.join("unreal_full_ViT_small_big_nn_checkpoint_20240819-2003.pth");
    if gpu().is_none() || !ckpt.exists() {
        return;
    }
    let out = scratch("e.npy");
    let (ok, log) = stepp(&[
        "score",
        "--model",
        ckpt.to_str().unwrap(),
        "--features",
        fixture("autoencoder/features.npy").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{log}");
    let (_, got) = npy::read_f32(&out).unwrap();
    let (_, want) = npy::read_f32(&fixture(
        "autoencoder/errors_unreal_full_ViT_small_big_nn_checkpoint_20240819-2003.npy",
    ))
    .unwrap();
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() <= 1e-5 * w.abs(), "{g} vs {w}");
    }
}

#[test]
fn infer_writes_costs_segments_and_an_overlay() {
    if gpu().is_none() {
        return;
    }
    let (cost, overlay, segs) = (scratch("c.npy"), scratch("o.png"), scratch("s.npy"));
    let ae = scratch("ae.safetensors");
    stepp::bench::seeded_autoencoder(&[64, 32, 64])
        .save(&ae)
        .unwrap();
    let (ok, log) = stepp(&[
        "infer",
        "--image",
        fixture("preprocess/cv2_140x98.png").to_str().unwrap(),
        "--weights",
        fixture("backbone/tiny_reg/model.pth").to_str().unwrap(),
        "--model",
        ae.to_str().unwrap(),
        "--size",
        "112",
        "--segments",
        "30",
        "--precision",
        "f32",
        "--out",
        cost.to_str().unwrap(),
        "--overlay",
        overlay.to_str().unwrap(),
        "--segments-out",
        segs.to_str().unwrap(),
    ]);
    assert!(ok, "{log}");
    let (shape, c) = npy::read_f32(&cost).unwrap();
    assert_eq!(shape, vec![98, 140]);
    assert!(c.iter().all(|v| (0.0..=1.0).contains(v)));
    let img = stepp::features::preprocess::RgbImage::open(&overlay).unwrap();
    assert_eq!((img.width, img.height), (140, 98));
    assert!(std::fs::metadata(&segs).unwrap().len() > 112 * 112 * 4);
}

#[test]
fn bad_input_fails_clearly_and_leaves_no_output() {
    let out = scratch("never.npy");
    let text = scratch("notes.png");
    std::fs::write(&text, b"not an image").unwrap();
    let tiny = fixture("backbone/tiny_reg/model.pth");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec![
                "features",
                "--image",
                text.to_str().unwrap(),
                "--weights",
                tiny.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            "notes.png",
        ),
        (
            vec![
                "features",
                "--image",
                text.to_str().unwrap(),
                "--weights",
                tiny.to_str().unwrap(),
                "--size",
                "100",
                "--out",
                out.to_str().unwrap(),
            ],
            "multiple of the 14",
        ),
        (
            vec![
                "features",
                "--image",
                text.to_str().unwrap(),
                "--weights",
                text.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            "notes.png",
        ),
        (
            vec![
                "features",
                "--image",
                text.to_str().unwrap(),
                "--weights",
                "/no/such/file.pth",
                "--out",
                out.to_str().unwrap(),
            ],
            "/no/such/file.pth",
        ),
        (
            vec![
                "score",
                "--model",
                tiny.to_str().unwrap(),
                "--features",
                text.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            "not a STEPP autoencoder",
        ),
        (
            vec![
                "features",
                "--preprocessed",
                text.to_str().unwrap(),
                "--weights",
                tiny.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            "not a .npy",
        ),
    ];
    for (args, needle) in cases {
        let (ok, log) = stepp(&args);
        assert!(!ok, "{args:?} succeeded");
        assert!(
            log.contains("error:") && log.contains(needle),
            "{args:?}: {log}"
        );
        assert!(!out.exists(), "{args:?} left an output file");
    }
}

#[test]
fn the_demo_runs_end_to_end_and_says_it_uses_seeded_weights() {
    if gpu().is_none() {
        return;
    }
    let out = scratch("demo");
    let (ok, log) = stepp(&[
        "demo",
        "--out",
        out.to_str().unwrap(),
        "--frames",
        "30",
        "--size",
        "56",
        "--seeded-weights",
    ]);
    assert!(ok, "{log}");
    assert!(
        log.contains("seeded random ViT-S/14") && log.contains("4/4"),
        "{log}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["run_frames"].as_u64(), Some(10));
    assert!(summary["heldout_accuracy"].as_f64().unwrap() > 0.0);
    for f in ["walk.mcap", "run.mcap", "model.safetensors", "loss.png"] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    assert_eq!(std::fs::read_dir(out.join("overlays")).unwrap().count(), 10);
}
