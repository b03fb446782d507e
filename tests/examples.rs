//! The examples an embedder starts from run, and the README shows them as they are.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

fn example(name: &str) -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR"))
        .parent()
        .unwrap()
        .join("debug/examples")
        .join(name)
}

fn checkpoint(d: &Path) -> String {
    let model = d.join("model.safetensors");
    stepp::autoencoder::Autoencoder::seeded(&[384, 32, 384])
        .save(&model)
        .unwrap();
    model.to_string_lossy().into_owned()
}

fn run(name: &str, args: &[&str]) -> String {
    let o = Command::new(example(name)).args(args).output().unwrap();
    let text =
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "example {name}: {text}");
    text
}

#[test]
fn the_cost_image_example_writes_the_photos_cost() {
    if gpu().is_none() {
        return;
    }
    let d = std::env::temp_dir().join(format!("stepp-example-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let (model, out) = (checkpoint(&d), d.join("cost.npy"));
    let photo = fixture("preprocess/src.png");
    let text = run(
        "cost_image",
        &[
            &model,
            photo.to_str().unwrap(),
            out.to_str().unwrap(),
            "--seeded-weights",
        ],
    );
    assert!(
        text.contains("320x240:") && text.contains("% traversable"),
        "{text}"
    );
    let (shape, cost) = stepp::npy::read_f32(&out).unwrap();
    assert_eq!(shape, vec![240, 320]);
    assert!(cost.iter().all(|c| (0.0..=1.0).contains(c)));
}

#[test]
fn the_camera_loop_example_remembers_the_floor() {
    if gpu().is_none() {
        return;
    }
    let d = std::env::temp_dir().join(format!("stepp-example-loop-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let text = run("camera_loop", &[&checkpoint(&d), "--seeded-weights"]);
    let points: Vec<usize> = text
        .lines()
        .filter_map(|l| l.split(", ").nth(1)?.split(' ').next()?.parse().ok())
        .collect();
    assert_eq!(points.len(), 5, "{text}");
    assert!(
        points[0] > 100 && points.windows(2).all(|w| w[1] >= w[0]),
        "{text}"
    );
}

/// The README's "Use it from Rust" block is examples/cost_image.rs from its `README:` mark,
/// and its "Use it from Python" block is examples/python/minimal.py: the examples are what
/// the tests run.
#[test]
fn the_readme_shows_the_tested_examples() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let rust = std::fs::read_to_string(root.join("examples/cost_image.rs")).unwrap();
    let body =
        &rust[rust.find("// README: from here\n").unwrap() + "// README: from here\n".len()..];
    let body: String = body
        .lines()
        .take_while(|l| *l != "}")
        .map(|l| l.strip_prefix("    ").unwrap_or(l).to_string() + "\n")
        .collect();
    assert!(
        readme.contains(&body),
        "README's Rust example differs from examples/cost_image.rs:\n{body}"
    );
    let py = std::fs::read_to_string(root.join("examples/python/minimal.py")).unwrap();
    assert!(
        readme.contains(&py),
        "README's Python example differs from examples/python/minimal.py"
    );
}

/// An embedder decides what to do from `Error::kind()`: a missing file, a file that is not
/// a checkpoint, a setting that cannot work (said before any device opens, so no GPU is
/// needed here), an adapter that is not there, and, with a GPU, a frame that cannot be used.
#[test]
fn the_entry_points_errors_say_their_kind() {
    use stepp::{ErrorKind, Options, Stepp, Weights};
    let d = std::env::temp_dir().join(format!("stepp-example-kinds-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let kind = |model: &Path, opts: &Options| match Stepp::from_checkpoint(model, opts) {
        Ok(_) => panic!("{} opened", model.display()),
        Err(e) => (e.kind(), e.to_string()),
    };
    let seeded = Options::default().weights(Weights::Seeded);
    let (k, m) = kind(&d.join("nope.pth"), &seeded);
    assert_eq!(k, ErrorKind::NotFound, "{m}");
    std::fs::write(d.join("bad.pth"), b"not a checkpoint").unwrap();
    let (k, m) = kind(&d.join("bad.pth"), &seeded);
    assert_eq!(k, ErrorKind::BadFile, "{m}");
    assert!(m.contains("bad.pth"), "{m}");
    let model = PathBuf::from(checkpoint(&d));
    let (k, m) = kind(&model, &seeded.clone().size(100));
    assert_eq!(k, ErrorKind::Config, "{m}");
    assert!(m.contains("100x100") && m.contains("98x98"), "{m}");
    let (k, m) = kind(&model, &seeded.clone().size(56).compactness(1e6));
    assert_eq!(k, ErrorKind::Config, "{m}");
    assert!(m.contains("compactness"), "{m}");
    let (k, m) = kind(&model, &seeded.clone().size(56).segments(0));
    assert_eq!(k, ErrorKind::Config, "{m}");
    let (k, m) = kind(
        &model,
        &seeded.clone().size(56).adapter("no-such-adapter-anywhere"),
    );
    assert_eq!(k, ErrorKind::Gpu, "{m}");
    assert!(m.contains("no-such-adapter-anywhere"), "{m}");
    let Some(gpu) = gpu() else { return };
    let engine = Stepp::from_checkpoint(&model, &seeded.size(56).segments(12).gpu(gpu)).unwrap();
    let torn = stepp::RgbImage {
        width: 64,
        height: 48,
        data: vec![0; 100],
    };
    let Err(e) = engine.process(&torn, stepp::Want::COST) else {
        panic!("a torn image was processed")
    };
    assert_eq!(e.kind(), ErrorKind::BadInput, "{e}");
    assert!(e.to_string().contains("64x48"), "{e}");
    // one torn frame among several: the call fails naming it, before anything runs
    let whole = stepp::RgbImage {
        width: 64,
        height: 48,
        data: vec![0; 64 * 48 * 3],
    };
    let Err(e) = engine.process(&[&whole, &torn], stepp::Want::COST) else {
        panic!("a torn image was processed")
    };
    assert_eq!(e.kind(), ErrorKind::BadInput, "{e}");
    assert!(e.to_string().contains("frame 2 of 2"), "{e}");
}
