//! Feeding frames from your own robot loop (a ROS node, a camera SDK) into the pipeline
//! the `stepp node` runs: each frame's RGB image, depth image and poses in; its cost image
//! and the remembered pointcloud (in the odometry frame) out.
//!
//!     cargo run --release --example camera_loop -- MODEL [--seeded-weights]
//!
//! The frames here are made up (a flat floor 1.6 m below a camera looking down); replace
//! `next_frame` with your driver's data.

use std::sync::Arc;

use glam::{DQuat, DVec3};
use stepp::data::frames::Depth;
use stepp::data::geometry::{Camera, Distortion, Rigid, optical_in_body};
use stepp::data::messages::Header;
use stepp::{Frame, Options, Pipeline, RgbImage, RunConfig, Stepp, Weights};

/// Your camera's intrinsics (from its CameraInfo).
fn camera() -> Camera {
    Camera {
        width: 160,
        height: 120,
        fx: 120.0,
        fy: 120.0,
        cx: 80.0,
        cy: 60.0,
        model: Distortion::None,
        d: vec![],
    }
}

/// One frame as a driver would give it: RGB, aligned depth (metres), the base's pose in
/// odom and the camera's (base pose composed with the camera's extrinsic).
fn next_frame(i: u64, cam: &Camera) -> Frame {
    let base = Rigid {
        rotation: DQuat::IDENTITY,
        translation: DVec3::new(0.1 * i as f64, 0.0, 0.0),
    };
    let camera_pose = Rigid {
        rotation: DQuat::from_rotation_y(0.5) * optical_in_body(),
        translation: base.translation + DVec3::new(0.0, 0.0, 1.6),
    };
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut metres = vec![0.0f32; w * h];
    for v in 0..h {
        for u in 0..w {
            // the ray through (u, v) meets the floor z = 0
            let ray = DVec3::new(
                (u as f64 + 0.5 - cam.cx) / cam.fx,
                (v as f64 + 0.5 - cam.cy) / cam.fy,
                1.0,
            );
            let d = camera_pose.rotation * ray;
            if d.z < -1e-6 {
                metres[v * w + u] = (-camera_pose.translation.z / d.z) as f32;
            }
        }
    }
    let stamp_ns = 1_700_000_000_000_000_000 + i * 100_000_000;
    Frame {
        stamp_ns,
        rgb: RgbImage {
            width: w,
            height: h,
            data: (0..w * h * 3)
                .map(|k| ((k as u64 * 7 + i * 31) % 200) as u8 + 30)
                .collect(),
        },
        depth: Arc::new(Depth {
            width: w,
            height: h,
            metres,
            header: Header {
                stamp_ns,
                frame_id: "camera".into(),
            },
        }),
        camera_pose,
        base_pose: base,
        // the pipeline's camera; the depth image here is registered to it
        camera: None,
        depth_camera: None,
        epoch: 0,
        camera_index: 0,
    }
}

fn main() -> stepp::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let Some(model) = args.get(1) else {
        eprintln!("usage: camera_loop MODEL [--seeded-weights]");
        std::process::exit(2);
    };
    let mut opts = Options::default();
    if args.iter().any(|a| a == "--seeded-weights") {
        opts = opts.weights(Weights::Seeded).size(112).segments(30);
    }
    let engine = Stepp::from_checkpoint(model, &opts)?;
    let cam = camera();
    let pipeline = Pipeline::new(engine, cam.clone(), RunConfig::default());
    for i in 0..5 {
        let frame = next_frame(i, &cam);
        let (cost, cloud) = pipeline.process(&frame)?;
        let grid = pipeline.costmap(&frame, &cloud);
        let known = grid.data.iter().filter(|&&c| c >= 0).count();
        println!(
            "frame {i}: cost image {}x{}, {} points remembered, {known} costmap cells known",
            cost.width,
            cost.height,
            cloud.len()
        );
    }
    Ok(())
}
