//! The cost image of one photo, from your own Rust code:
//!
//!     cargo run --release --example cost_image -- MODEL PHOTO COST.npy
//!
//! MODEL: the authors' .pth, a stepp .safetensors, or a `stepp weights fetch` name.
//! With `--seeded-weights` last, no DINOv2 weights are needed (the features mean nothing).

use stepp::{Options, RgbImage, Stepp, Want, Weights};

fn main() -> stepp::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let [_, model, photo, out, rest @ ..] = args.as_slice() else {
        eprintln!("usage: cost_image MODEL PHOTO COST.npy [--seeded-weights]");
        std::process::exit(2);
    };
    let mut opts = Options::default();
    if rest.iter().any(|a| a == "--seeded-weights") {
        opts = opts.weights(Weights::Seeded).size(112).segments(30);
    }
    // README: from here
    let engine = Stepp::from_checkpoint(model, &opts)?;
    let img = RgbImage::open(photo.as_ref())?;
    let frame = engine.process(&img, Want::COST)?.cost.expect("asked for");
    let threshold = engine.config().cost.threshold();
    let traversable = frame.cost.iter().filter(|&&c| c < threshold).count();
    println!(
        "{}x{}: {:.0}% traversable (cost below {threshold})",
        frame.width,
        frame.height,
        100.0 * traversable as f64 / frame.cost.len() as f64
    );
    stepp::npy::write_f32(out.as_ref(), &[frame.height, frame.width], &frame.cost)
}
