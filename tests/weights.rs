//! Checkpoint readers: both real DINOv2 layouts, the authors' autoencoder checkpoints, and
//! every kind of bad file giving an error that names the file and what was wrong.

mod common;

use std::io::Write;
use std::path::{Path, PathBuf};

use common::fixture;
use stepp::features::vit::VitWeights;
use stepp::weights::{TensorMap, seeded};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stepp-weights-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn zip_with(path: &Path, entries: &[(&str, &[u8])]) {
    let f = std::fs::File::create(path).unwrap();
    let mut z = zip::ZipWriter::new(f);
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in entries {
        z.start_file(*name, opts).unwrap();
        z.write_all(data).unwrap();
    }
    z.finish().unwrap();
}

#[test]
fn meta_pth_reads_every_tensor() {
    let m = TensorMap::load(&fixture("backbone/tiny_reg/model.pth")).unwrap();
    let t = m.get("blocks.1.attn.qkv.weight").unwrap();
    assert_eq!(t.shape, vec![192, 64]);
    assert_eq!(m.get("register_tokens").unwrap().shape, vec![1, 2, 64]);
    // Same values as the seeded generator that wrote them (seed 7).
    let want = seeded::tensor("blocks.1.attn.qkv.weight", &[192, 64], 7);
    assert_eq!(t.data, want.data);
}

#[test]
fn authors_autoencoder_checkpoints_read() {
    let Some(ckpts) = common::upstream_checkpoints() else {
        return;
    };
    let mut n = 0;
    for p in ckpts {
        {
            let m = TensorMap::load(&p).unwrap();
            assert_eq!(m.get("model.0.weight").unwrap().shape, vec![256, 384]);
            assert_eq!(m.get("model.14.weight").unwrap().shape, vec![384, 256]);
            let params: usize = m.tensors.values().map(|t| t.numel()).sum();
            // 384-256-128-64-32-64-128-256-384 with biases is 283,936 parameters (the
            // reference notes say 283,808, which does not add up).
            assert_eq!(params, 283_936, "{}", p.display());
            n += 1;
        }
    }
    assert_eq!(n, 3);
}

#[test]
fn forbidden_global_is_refused_by_name() {
    let p = scratch("evil.pth");
    // protocol 2: GLOBAL posix.system, ('ls',), REDUCE, STOP
    let pkl = b"\x80\x02cposix\nsystem\nq\x00X\x02\x00\x00\x00lsq\x01\x85q\x02Rq\x03.";
    zip_with(&p, &[("evil/data.pkl", pkl), ("evil/byteorder", b"little")]);
    let err = TensorMap::load(&p).unwrap_err().to_string();
    assert!(
        err.contains("posix.system") && err.contains("evil.pth"),
        "{err}"
    );
}

#[test]
fn truncated_and_corrupt_pth_are_errors() {
    let good = std::fs::read(fixture("backbone/tiny_reg/model.pth")).unwrap();
    let p = scratch("truncated.pth");
    std::fs::write(&p, &good[..good.len() / 2]).unwrap();
    let err = TensorMap::load(&p).unwrap_err().to_string();
    assert!(err.contains("truncated.pth"), "{err}");

    // Flip bytes inside the first tensor's data: the zip CRC catches it.
    let mut bad = good.clone();
    let at = good.windows(4).position(|w| w == b"PK\x03\x04").unwrap() + 2000;
    for b in &mut bad[at..at + 64] {
        *b ^= 0x5a;
    }
    let p = scratch("corrupt.pth");
    std::fs::write(&p, &bad).unwrap();
    let err = TensorMap::load(&p).map(|_| ()).unwrap_err().to_string();
    assert!(err.contains("corrupt.pth"), "{err}");

    let p = scratch("tiny.pth");
    std::fs::write(&p, b"PK").unwrap();
    assert!(
        TensorMap::load(&p)
            .unwrap_err()
            .to_string()
            .contains("too short")
    );
}

#[test]
fn truncated_safetensors_is_an_error() {
    let good = std::fs::read(fixture("backbone/tiny_reg/model.safetensors")).unwrap();
    let p = scratch("cut.safetensors");
    std::fs::write(&p, &good[..good.len() - 1000]).unwrap();
    let err = TensorMap::load(&p).unwrap_err().to_string();
    assert!(
        err.contains("cut.safetensors") && err.contains("truncated"),
        "{err}"
    );
    std::fs::write(&p, b"\xff\xff\xff\xff\xff\xff\xff\x00garbage").unwrap();
    let err = TensorMap::load(&p).unwrap_err().to_string();
    assert!(err.contains("not a safetensors file"), "{err}");
}

#[test]
fn wrong_shapes_name_the_tensor_and_the_expected_shape() {
    let mut m = seeded::dinov2_state_dict(64, 2, 0, 8, 3);
    m.tensors.get_mut("blocks.1.mlp.fc2.weight").unwrap().shape = vec![64, 255];
    let err = VitWeights::from_tensors(&m, None).unwrap_err().to_string();
    assert!(
        err.contains("blocks.1.mlp.fc2.weight") && err.contains("[64, 256]"),
        "{err}"
    );

    let mut m = seeded::dinov2_state_dict(64, 2, 0, 8, 3);
    m.tensors.remove("blocks.0.ls2.gamma");
    let err = VitWeights::from_tensors(&m, None).unwrap_err().to_string();
    assert!(
        err.contains("blocks.0.ls2.gamma") && err.contains("missing"),
        "{err}"
    );

    let mut m = seeded::dinov2_state_dict(64, 1, 0, 8, 3);
    m.tensors.get_mut("norm.bias").unwrap().data[3] = f32::NAN;
    let err = VitWeights::from_tensors(&m, None).unwrap_err().to_string();
    assert!(
        err.contains("norm.bias") && err.contains("non-finite"),
        "{err}"
    );
}

#[test]
fn a_checkpoint_of_something_else_is_not_taken_for_dinov2() {
    let Some(p) =
        common::upstream_checkpoint("unreal_full_ViT_small_big_nn_checkpoint_20240819-2003.pth")
    else {
        return;
    };
    let err = VitWeights::load(&p).unwrap_err().to_string();
    assert!(
        err.contains("not a DINOv2 checkpoint") && err.contains("model.0"),
        "{err}"
    );
}
