//! Preprocessing against OpenCV's cv2.resize(INTER_LINEAR) (fixtures from
//! scripts/make_preprocess_fixtures.py) and torchvision's normalisation.

mod common;

use common::fixture;
use stepp::features::preprocess::{
    IMAGENET_MEAN, IMAGENET_STD, RgbImage, normalize, resize_linear,
};

#[test]
fn resize_matches_opencv_within_one_level() {
    let src = RgbImage::open(&fixture("preprocess/src.png")).unwrap();
    for (w, h) in [(224, 224), (140, 98), (700, 700), (160, 120), (333, 250)] {
        let want = RgbImage::open(&fixture(&format!("preprocess/cv2_{w}x{h}.png"))).unwrap();
        let got = resize_linear(&src, w, h);
        assert_eq!((got.width, got.height), (want.width, want.height));
        let mut worst = 0i32;
        let mut off = 0usize;
        for (a, b) in got.data.iter().zip(&want.data) {
            let d = (*a as i32 - *b as i32).abs();
            worst = worst.max(d);
            off += (d > 0) as usize;
        }
        assert!(worst <= 1, "{w}x{h}: max difference {worst}/255 from cv2");
        let exact = 1.0 - off as f64 / got.data.len() as f64;
        eprintln!("{w}x{h}: {:.3}% of values bit-exact", 100.0 * exact);
        // The README states bit-exact on at least 99.6% of the values.
        assert!(
            exact >= 0.996,
            "{w}x{h}: only {:.3}% of values equal cv2's exactly (README: >= 99.6%)",
            100.0 * exact
        );
    }
}

#[test]
fn normalisation_is_imagenet() {
    let img = RgbImage {
        width: 2,
        height: 1,
        data: vec![0, 128, 255, 10, 20, 30],
    };
    let x = normalize(&img);
    assert_eq!(x.len(), 6);
    assert!((x[0] - (0.0 - IMAGENET_MEAN[0]) / IMAGENET_STD[0]).abs() < 1e-6);
    assert!((x[2] - (128.0 / 255.0 - IMAGENET_MEAN[1]) / IMAGENET_STD[1]).abs() < 1e-6);
    assert!((x[5] - (30.0 / 255.0 - IMAGENET_MEAN[2]) / IMAGENET_STD[2]).abs() < 1e-6);
}

#[test]
fn a_file_that_is_not_an_image_is_named_in_the_error() {
    let dir = std::env::temp_dir().join(format!("stepp-pre-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("notes.png");
    std::fs::write(&p, b"this is text, not a PNG").unwrap();
    let err = RgbImage::open(&p).unwrap_err().to_string();
    assert!(
        err.contains("notes.png") && err.contains("not a readable"),
        "{err}"
    );
}

/// The GPU's resize + normalise from RGB8 against the twin: the same bits, for the backbone
/// input and SLIC's packed pixels, downscaling and upscaling, square and not, and byte
/// counts that are not a multiple of 4 (the upload pads the last word).
#[test]
fn gpu_preprocessing_is_bit_identical_to_the_twin() {
    let Some(gpu) = common::gpu() else { return };
    let src = RgbImage::open(&fixture("preprocess/src.png")).unwrap();
    let odd = resize_linear(&src, 37, 23);
    let cases = [
        (&src, 224, 224),
        (&src, 700, 700),
        (&src, 333, 250),
        (&odd, 70, 42),
        (&odd, 37, 23),
        (&odd, 14, 28),
    ];
    for (img, w, h) in cases {
        let small = resize_linear(img, w, h);
        let want = normalize(&small);
        let (input, rgb) =
            stepp::features::gpu_preprocess::preprocess_on_gpu(&gpu, img, w, h).unwrap();
        let label = format!("{}x{} -> {w}x{h}", img.width, img.height);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let differ = bits(&input)
            .iter()
            .zip(bits(&want))
            .filter(|(a, b)| **a != *b)
            .count();
        assert_eq!(
            differ, 0,
            "{label}: {differ} input values differ from the twin's bits"
        );
        assert_eq!(
            rgb,
            stepp::segments::slic::pack_rgb(&small.data),
            "{label}: SLIC's packed pixels differ from the twin's resize"
        );
    }
}
