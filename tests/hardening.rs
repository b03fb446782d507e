//! Hostile files and concurrent callers: the crafted inputs a review found (each must give a
//! clear error naming the file and what was wrong, never a panic or a huge allocation), a
//! bounded fuzz campaign over every reader in memory-capped child processes, and the engine
//! called from several threads at once giving exactly the sequential results.

mod common;

use std::path::Path;
use std::sync::Arc;

use common::{fixture, gpu};
use stepp::autoencoder::Autoencoder;
use stepp::autoencoder::gpu::GpuAutoencoder;
use stepp::engine::{Stepp, Want};
use stepp::features::preprocess::{RgbImage, resize_linear};
use stepp::fuzz::pth_bytes;
use stepp::weights::TensorMap;

/// The error of reading `bytes` as a checkpoint named `name`; it must name the file.
fn checkpoint_error(name: &str, bytes: &[u8]) -> String {
    let e = TensorMap::parse(Path::new(name), bytes)
        .map(|_| ())
        .expect_err("hostile checkpoint was accepted")
        .to_string();
    assert!(e.contains(name), "error does not name the file: {e}");
    e
}

/// A torch zip whose data.pkl is `pickle` (and one 8-byte storage '0').
fn pth_with_pickle(pickle: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let o =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("archive/data.pkl", o).unwrap();
    z.write_all(pickle).unwrap();
    z.start_file("archive/data/0", o).unwrap();
    z.write_all(&[0u8; 8]).unwrap();
    z.finish().unwrap().into_inner()
}

#[test]
fn pth_zip_entry_claiming_more_than_the_file_is_refused() {
    let mut b = pth_bytes(&[("w", &[2], &[1.0, 2.0])]);
    // Central directory entries (PK\1\2): sizes at +20 (compressed) and +24 (uncompressed).
    let mut at = 0;
    while let Some(i) = b[at..].windows(4).position(|w| w == b"PK\x01\x02") {
        let p = at + i;
        b[p + 20..p + 24].copy_from_slice(&u32::MAX.to_le_bytes());
        b[p + 24..p + 28].copy_from_slice(&u32::MAX.to_le_bytes());
        at = p + 4;
    }
    let e = checkpoint_error("claims.pth", &b);
    assert!(
        e.contains("more than the file can hold") || e.contains("not a readable torch zip"),
        "{e}"
    );
}

#[test]
fn pth_shapes_larger_than_their_storage_are_refused() {
    // shape (10^12,) over a 2-element storage, contiguous
    let e = checkpoint_error(
        "big.pth",
        &pth_bytes(&[("w", &[1_000_000_000_000], &[1.0, 2.0])]),
    );
    assert!(e.contains("reach past its storage"), "{e}");
    // a shape whose product overflows 64 bits
    let e = checkpoint_error(
        "overflow.pth",
        &pth_bytes(&[("w", &[65536, 65536, 65536, 65536], &[1.0, 2.0])]),
    );
    assert!(e.contains("reach past its storage"), "{e}");
    // shape (4,) with stride (2,) over 4 elements: its last element lies past the storage
    let mut pkl = b"\x80\x02ccollections\nOrderedDict\n)R(X\x01\x00\x00\x00wctorch._utils\n_rebuild_tensor_v2\n((X\x07\x00\x00\x00storagectorch\nFloatStorage\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x02tQK\x00(K\x04t(K\x02t\x89ccollections\nOrderedDict\n)RtRu.".to_vec();
    let e = checkpoint_error("strided.pth", &pth_with_pickle(&pkl));
    assert!(e.contains("reach past its storage"), "{e}");
    // the same with stride (1,) and shape (2,) reads
    pkl = pkl.replace_all(b"(K\x04t(K\x02t", b"(K\x02t(K\x01t");
    TensorMap::parse(Path::new("ok.pth"), &pth_with_pickle(&pkl)).unwrap();
}

trait ReplaceAll {
    fn replace_all(&self, from: &[u8], to: &[u8]) -> Vec<u8>;
}
impl ReplaceAll for Vec<u8> {
    fn replace_all(&self, from: &[u8], to: &[u8]) -> Vec<u8> {
        let i = self.windows(from.len()).position(|w| w == from).unwrap();
        [&self[..i], to, &self[i + from.len()..]].concat()
    }
}

#[test]
fn pickle_bombs_and_deep_nesting_are_refused() {
    let t = std::time::Instant::now();
    // DUP/TUPLE2 repeated: each round doubles the value (2^200 nodes if copied naively)
    let mut dup = b"\x80\x02N".to_vec();
    for _ in 0..200 {
        dup.extend_from_slice(b"2\x86");
    }
    dup.push(b'.');
    let e = checkpoint_error("dup.pth", &pth_with_pickle(&dup));
    assert!(e.contains("far more values"), "{e}");
    // memo GET/GET/TUPLE2 repeated
    let mut get = b"\x80\x02Nq\x00".to_vec();
    for _ in 0..200 {
        get.extend_from_slice(b"h\x00h\x00\x86q\x00");
    }
    get.push(b'.');
    let e = checkpoint_error("memo.pth", &pth_with_pickle(&get));
    assert!(e.contains("far more values"), "{e}");
    // 100,000 nested lists
    let mut deep = b"\x80\x02".to_vec();
    deep.extend(std::iter::repeat_n(b']', 100_000));
    deep.extend(std::iter::repeat_n(b'a', 99_999));
    deep.push(b'.');
    let e = checkpoint_error("deep.pth", &pth_with_pickle(&deep));
    assert!(e.contains("nest deeper"), "{e}");
    // and a nested tuple built by marks
    let mut marks = b"\x80\x02".to_vec();
    for _ in 0..100_000 {
        marks.extend_from_slice(b"(N");
    }
    marks.extend(std::iter::repeat_n(b't', 100_000));
    marks.push(b'.');
    let e = checkpoint_error("marks.pth", &pth_with_pickle(&marks));
    assert!(e.contains("nest deeper"), "{e}");
    assert!(t.elapsed().as_secs() < 10, "bombs took {:?}", t.elapsed());
}

fn npy(header: &str, body: &[u8]) -> Vec<u8> {
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend_from_slice(&(header.len() as u16).to_le_bytes());
    b.extend_from_slice(header.as_bytes());
    b.extend_from_slice(body);
    b
}

#[test]
fn npy_headers_that_used_to_panic_give_errors() {
    let cases = [
        "{'descr': '<f4', 'fortran_order': False, 'shape': ), }",
        "{'descr': '<f4', 'fortran_order': False, 'shape': , }",
        "{'descr': , 'fortran_order': False, 'shape': (2,), }",
        "{'descr': '<f4', 'shape': (2,), 'é': 1}",
        "{'descr': '<f4', 'fortran_order': False, 'shape': (4611686018427387904, 8), }",
        "{'descr': '<f4', 'fortran_order': False, 'shape': (-1,), }",
        "{'descr': '<f4'",
        "",
    ];
    for h in cases {
        let e = stepp::npy::parse_f32(Path::new("x.npy"), &npy(h, &[0; 8]))
            .map(|_| ())
            .expect_err(h)
            .to_string();
        assert!(e.starts_with("x.npy: "), "{h}: {e}");
    }
    // non-UTF-8 header bytes
    let mut b = npy("{'descr': '<f4'}", &[]);
    b[12] = 0xff;
    assert!(stepp::npy::parse_f32(Path::new("x.npy"), &b).is_err());
    // and a good one still reads
    let (shape, v) = stepp::npy::parse_f32(
        Path::new("x.npy"),
        &npy(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2,), }",
            bytemuck::cast_slice(&[1.5f32, -2.0]),
        ),
    )
    .unwrap();
    assert_eq!((shape, v), (vec![2], vec![1.5, -2.0]));
}

#[test]
fn safetensors_sizes_are_checked_without_overflow() {
    let st = |header: &str, body: &[u8]| {
        let mut b = (header.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(header.as_bytes());
        b.extend_from_slice(body);
        b
    };
    // 2^32 x 2^32 x 4 bytes wraps to 0 in 64-bit arithmetic: must not match offsets [0, 0]
    let e = checkpoint_error(
        "wrap.safetensors",
        &st(
            r#"{"w":{"dtype":"F32","shape":[4294967296,4294967296],"data_offsets":[0,0]}}"#,
            &[],
        ),
    );
    assert!(e.contains("does not hold"), "{e}");
    // a header length of 2^64 - 1
    let mut b = u64::MAX.to_le_bytes().to_vec();
    b.extend_from_slice(b"{}");
    let e = checkpoint_error("len.safetensors", &b);
    assert!(e.contains("past the end"), "{e}");
    // the autoencoder checkpoint's metadata path too
    let e = Autoencoder::parse(Path::new("ae.safetensors"), &b)
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ae.safetensors") && e.contains("past the end"),
        "{e}"
    );
}

#[test]
fn cdr_counts_cannot_reserve_more_than_the_message() {
    use stepp::data::cdr::CdrReader;
    use stepp::data::messages::TfMessage;
    // a TF message claiming 10^6 transforms in 12 bytes
    let mut m = vec![0, 1, 0, 0];
    m.extend_from_slice(&1_000_000u32.to_le_bytes());
    m.extend_from_slice(&[0; 4]);
    let e =
        TfMessage::decode(&mut CdrReader::new(&m, "topic /tf (tf2_msgs/msg/TFMessage)").unwrap())
            .unwrap_err()
            .to_string();
    assert!(
        e.contains("/tf") && e.contains("exceeds the message"),
        "{e}"
    );
    // an image whose step x height overflows
    let img = stepp::data::messages::Image {
        header: stepp::data::messages::Header {
            stamp_ns: 1,
            frame_id: "c".into(),
        },
        height: u32::MAX,
        width: 2,
        encoding: "rgb8".into(),
        is_bigendian: false,
        step: u32::MAX,
        data: vec![0; 64],
    };
    let e = stepp::data::frames::decode_rgb(
        stepp::data::messages::Image::SCHEMA,
        &img.encode(),
        "topic /cam",
    )
    .map(|_| ())
    .unwrap_err()
    .to_string();
    assert!(e.contains("/cam"), "{e}");
    let e = stepp::data::frames::decode_depth(&img.encode(), "topic /depth")
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("/depth"), "{e}");
}

#[test]
fn images_past_the_stated_maximum_are_refused() {
    // a valid PNG whose header claims 100000 x 100000 pixels
    let mut png = stepp::pictures::png_bytes(2, 2, &[7; 12]).unwrap();
    png[16..20].copy_from_slice(&100_000u32.to_be_bytes());
    png[20..24].copy_from_slice(&100_000u32.to_be_bytes());
    // fix the IHDR CRC so only the size is wrong
    let crc = crc32(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    let e = RgbImage::decode(&png).unwrap_err();
    assert!(e.contains("larger than stepp reads"), "{e}");
}

fn crc32(b: &[u8]) -> u32 {
    let mut c = !0u32;
    for &x in b {
        c ^= x as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

#[test]
fn mcap_chunks_and_records_with_impossible_lengths_are_refused() {
    use stepp::data::bag::Bag;
    let walk = stepp::data::synth::walk_bytes(
        &stepp::data::synth::SynthConfig {
            frames: 2,
            width: 16,
            height: 16,
            ..Default::default()
        },
        mcap::WriteOptions::new(),
    )
    .unwrap();
    // the first chunk (opcode 6 after the 33-byte header record) states 2^60 bytes
    let mut b = walk.clone();
    let chunk = 8 + 9 + u64::from_le_bytes(b[9..17].try_into().unwrap()) as usize;
    assert_eq!(b[chunk], 0x06);
    b[chunk + 9 + 16..chunk + 9 + 24].copy_from_slice(&(1u64 << 60).to_le_bytes());
    let e = Bag::from_bytes(Path::new("bomb.mcap"), b)
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("bomb.mcap") && e.contains("uncompressed"), "{e}");
    // the header record's profile string claims 3 GB
    let mut b = walk.clone();
    b[17..21].copy_from_slice(&3_000_000_000u32.to_le_bytes());
    let bag = Bag::from_bytes(Path::new("string.mcap"), b).unwrap();
    let e = bag.topics().map(|_| ()).unwrap_err().to_string();
    assert!(
        e.contains("string.mcap") && e.contains("does not fit"),
        "{e}"
    );
    // the untouched walk reads
    let bag = Bag::from_bytes(Path::new("walk.mcap"), walk).unwrap();
    assert!(bag.topics().unwrap().len() >= 5);
}

/// An autoencoder layer of width 0 (a crafted checkpoint whose widths still chain, 6 -> 0
/// -> 6) is refused where the checkpoint is read, naming the tensor, in both formats: it
/// used to load, and the host head then divided by its width.
#[test]
fn a_zero_width_autoencoder_layer_is_refused_when_read() {
    use stepp::weights::safetensors::serialize;
    let st = serialize(
        &[
            ("layers.0.weight", &[0, 6], &[]),
            ("layers.0.bias", &[0], &[]),
            ("layers.1.weight", &[6, 0], &[]),
            ("layers.1.bias", &[6], &[0.0; 6]),
        ],
        &[("format", stepp::autoencoder::FORMAT.to_string())],
    );
    let pth = pth_bytes(&[
        ("model.0.weight", &[0, 6], &[]),
        ("model.0.bias", &[0], &[]),
        ("model.2.weight", &[6, 0], &[]),
        ("model.2.bias", &[6], &[0.0; 6]),
    ]);
    for (name, bytes) in [("ae.safetensors", st), ("ae.pth", pth)] {
        let e = Autoencoder::parse(Path::new(name), &bytes)
            .err()
            .unwrap_or_else(|| panic!("{name}: a zero-width layer loaded"))
            .to_string();
        assert!(
            e.contains("at least one feature") && e.contains("weight"),
            "{e}"
        );
    }
}

#[test]
fn config_values_are_checked_for_sense() {
    use stepp::robot::pipeline::RunConfig;
    for (text, key) in [
        ("[cloud]\nvoxel = 0.0\n", "cloud.voxel"),
        ("[cloud]\nmax_range = 1.0\n", "cloud.max_range"),
        ("tolerance_ms = -5.0\n", "tolerance_ms"),
        ("[cloud]\nvoxel = nan\n", "cloud.voxel"),
        ("[cloud]\nvoxel_cost = \"mean\"\n", "voxel_cost"),
    ] {
        let e = RunConfig::parse(Path::new("c.toml"), text)
            .unwrap_err()
            .to_string();
        assert!(e.contains("c.toml") && e.contains(key), "{text}: {e}");
    }
    RunConfig::parse(Path::new("c.toml"), "[cloud]\nvoxel = 0.2\n").unwrap();
}

/// CI's fuzz budget: every reader, a fixed seed, in memory-capped child processes of the
/// real binary. Any panic, abort (a failed allocation under the 2 GiB cap), hang or input
/// slower than 1 s fails the test; the failing inputs are written for replay.
#[test]
fn fuzz_every_reader_with_a_fixed_budget() {
    let out = std::env::temp_dir().join(format!("stepp-fuzz-ci-{}", std::process::id()));
    std::fs::create_dir_all(&out).unwrap();
    let json = out.join("report.json");
    let execs = std::env::var("STEPP_FUZZ_EXECS").unwrap_or_else(|_| "20000".into());
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_stepp"))
        .args(["fuzz", "--execs", &execs, "--seed", "20261214"])
        .arg("--crashes")
        .arg(out.join("crashes"))
        .arg("--json")
        .arg(&json)
        .status()
        .unwrap();
    let reports: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap_or_default())
            .unwrap_or_default();
    assert!(
        status.success(),
        "stepp fuzz found failures (inputs under {}): {reports:#?}",
        out.display()
    );
    let names: Vec<&str> = reports
        .iter()
        .filter_map(|r| r["target"].as_str())
        .collect();
    assert_eq!(
        names,
        [
            "pth",
            "pickle",
            "safetensors",
            "npy",
            "mcap",
            "cdr",
            "image",
            "dataset",
            "tum",
            "config",
            "stream"
        ]
    );
    for r in &reports {
        let n: u64 = execs.parse().unwrap();
        assert_eq!(r["execs"].as_u64(), Some(n), "{r}");
        // mutation must reach past the first check: some inputs refused, and the seeds read
        assert!(r["refused"].as_u64().unwrap() > n / 10, "{r}");
        assert!(r["accepted"].as_u64().unwrap() >= 1, "{r}");
    }
}

fn tiny_engine_with(
    gpu: Arc<stepp::gpu::Gpu>,
    placement: stepp::Placement,
) -> (Stepp, Autoencoder) {
    let vit = common::tiny_vit();
    let ae = stepp::autoencoder::Autoencoder::seeded(&[64, 32, 64]);
    let mut cfg = common::tiny_engine_config();
    cfg.placement = placement;
    (Stepp::new(gpu, &vit, &ae, cfg).unwrap(), ae)
}

/// Different camera images: crops of the fixture photo, two camera sizes.
fn frames() -> Vec<RgbImage> {
    let src = RgbImage::open(&fixture("preprocess/src.png")).unwrap();
    (0..8)
        .map(|i| {
            let (w, h) = if i % 4 == 3 { (60, 44) } else { (80, 60) };
            let mut img = resize_linear(&src, w + 7 * i, h + 5 * i);
            img = RgbImage {
                width: w,
                height: h,
                data: (0..h)
                    .flat_map(|y| img.data[y * img.width * 3..][..w * 3].to_vec())
                    .collect(),
            };
            img
        })
        .collect()
}

/// One frame's superpixels and pooled features.
fn features_of(engine: &Stepp, img: &RgbImage) -> stepp::engine::SegmentFeatures {
    engine
        .process(img, Want::FEATURES)
        .unwrap()
        .features
        .unwrap()
}

/// Max |a - b| over two equally long slices.
fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Concurrent callers must never see each other's frames. What "equal" can mean: the integer
/// results (SLIC labels, segment counts, cells per segment) are bit-identical; the float ones
/// go through segment pooling's float atomic adds, whose order the GPU does not fix, so under
/// concurrent load they may differ in the last bit (seen: 1.5e-8 on a cost) and are compared
/// at 1e-6. A mixed-up frame differs by far more: the test checks that too.
#[test]
fn four_threads_get_the_sequential_results() {
    let Some(gpu) = gpu() else { return };
    // SLIC natively on the host and the head there too (CPU adapters' default: the host
    // head's buffers then shared under the plan's lock), the head on the GPU after native
    // SLIC, and SLIC on the GPU (its plan's lock then shared by the threads too)
    use stepp::head::HeadPlacement;
    use stepp::segments::slic::SlicKernel;
    for (slic, head) in [
        (SlicKernel::Native, HeadPlacement::Host),
        (SlicKernel::Native, HeadPlacement::Gpu),
        (SlicKernel::Window, HeadPlacement::Gpu),
    ] {
        // (several frames of one call batched, beside the single frames)
        let placement = stepp::Placement {
            slic: Some(slic),
            head: Some(head),
            batch: Some(true),
            ..Default::default()
        };
        let (engine, ae) = tiny_engine_with(gpu.clone(), placement);
        four_threads_on(&gpu, engine, &ae);
    }
}

fn four_threads_on(gpu: &Arc<stepp::gpu::Gpu>, engine: Stepp, ae: &Autoencoder) {
    let images = frames();
    let sequential: Vec<Vec<f32>> = images
        .iter()
        .map(|img| engine.process(img, Want::COST).unwrap().cost.unwrap().cost)
        .collect();
    // Different images must give clearly different costs, or mixing could not be seen.
    for i in 0..images.len() {
        for j in 0..i {
            if images[i].width == images[j].width {
                let d = max_diff(&sequential[i], &sequential[j]);
                assert!(
                    d > 1e-3,
                    "images {i} and {j} give near-identical costs ({d})"
                );
            }
        }
    }
    let seq_features: Vec<_> = images.iter().map(|img| features_of(&engine, img)).collect();
    let engine = Arc::new(engine);
    let gae = Arc::new(GpuAutoencoder::new(gpu.clone(), ae).unwrap());
    let rows: Vec<Vec<f32>> = (0..4)
        .map(|t| common::random(37 * 64, 40 + t, 1.0))
        .collect();
    let seq_errors: Vec<Vec<f32>> = rows
        .iter()
        .map(|r| gae.reconstruction_errors(r, 37).unwrap())
        .collect();
    let seq_features = Arc::new(seq_features);
    let mut handles = vec![];
    for t in 0..4usize {
        let (engine, gae, images, sequential, seq_features, row, want_err) = (
            engine.clone(),
            gae.clone(),
            images.clone(),
            sequential.clone(),
            seq_features.clone(),
            rows[t].clone(),
            seq_errors[t].clone(),
        );
        handles.push(std::thread::spawn(move || {
            for k in 0..8 {
                let i = (t * 3 + k * 5) % images.len();
                let got = engine
                    .process(&images[i], Want::COST)
                    .unwrap()
                    .cost
                    .unwrap();
                let d = max_diff(&got.cost, &sequential[i]);
                assert!(
                    d <= 1e-6,
                    "thread {t} frame {k}: image {i}'s cost differs from the sequential run by {d}"
                );
                if k % 4 == 1 {
                    // two frames batched, of two camera sizes or one
                    let j = (i + 1 + t) % images.len();
                    let both = engine
                        .process(&[&images[i], &images[j]], Want::COST)
                        .unwrap();
                    for (f, n) in both.iter().zip([i, j]) {
                        let d = max_diff(&f.cost.as_ref().unwrap().cost, &sequential[n]);
                        assert!(d <= 1e-6, "thread {t}: batched image {n} differs by {d}");
                    }
                }
                if k % 2 == 0 {
                    let f = features_of(&engine, &images[i]);
                    let want = &seq_features[i];
                    assert!(
                        f.labels == want.labels && f.count == want.count && f.cells == want.cells,
                        "thread {t}: segments of image {i} differ"
                    );
                    let d = max_diff(&f.means, &want.means);
                    assert!(d <= 1e-6, "thread {t}: features of image {i} differ by {d}");
                    let out = engine
                        .process(&images[i], Want::COST.with_segments())
                        .unwrap();
                    let (c, seg) = (out.cost.unwrap(), out.segments.unwrap());
                    assert!(max_diff(&c.cost, &sequential[i]) <= 1e-6);
                    assert!(seg.labels == want.labels && seg.cells == want.cells);
                }
                let e = gae.reconstruction_errors(&row, 37).unwrap();
                assert!(e == want_err, "thread {t}: autoencoder errors differ");
            }
        }));
    }
    for h in handles {
        h.join().unwrap();
    }
}

/// Inputs that fuzzing found (tests/fixtures/fuzz/<target>-<seed>-<index>.bin): each must now
/// be read to an answer (an error, or the data it still holds) without a panic.
#[test]
fn inputs_fuzzing_found_stay_fixed() {
    let dir = fixture("fuzz");
    let targets = stepp::fuzz::targets();
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        let target = name.split('-').next().unwrap();
        let t = targets
            .iter()
            .find(|t| t.name == target)
            .unwrap_or_else(|| panic!("{name}: no fuzz target '{target}'"));
        let bytes = std::fs::read(&p).unwrap();
        let r = std::panic::catch_unwind(|| (t.run)(&bytes));
        assert!(r.is_ok(), "{name} panics the {target} reader again");
        n += 1;
    }
    assert!(
        n >= 5,
        "the regression inputs are missing from {}",
        dir.display()
    );
}
