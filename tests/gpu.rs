//! The GPU machinery: adapter errors, pipeline caching, validation errors surfacing as
//! errors instead of zeroed output.

mod common;

use common::{coop_gpu, fixture, gpu};
use stepp::features::ops::AttentionKernel;
use stepp::gpu::{Elem, Gpu, GpuOptions, PipelineKey, Precision};
use stepp::nn::matmul::MatmulKernel;

#[test]
fn a_missing_adapter_says_how_to_get_one() {
    let err = Gpu::new(GpuOptions {
        adapter: Some("no-such-adapter-xyz".into()),
        ..Default::default()
    })
    .err()
    .unwrap()
    .to_string();
    assert!(
        err.contains("no-such-adapter-xyz") && err.contains("mesa-vulkan-drivers"),
        "{err}"
    );
}

#[test]
fn pipelines_are_built_once_per_key() {
    let Some(gpu) = gpu() else { return };
    let key = PipelineKey::new("layernorm", Elem::F32, Elem::F32);
    let a = gpu.pipeline(&key).unwrap();
    let b = gpu.pipeline(&key).unwrap();
    assert!(std::sync::Arc::ptr_eq(&a, &b));
    let c = gpu
        .pipeline(&PipelineKey::new("layernorm", Elem::F32, Elem::F16))
        .unwrap();
    assert!(!std::sync::Arc::ptr_eq(&a, &c));
}

#[test]
fn a_validation_error_is_an_error_not_a_zeroed_buffer() {
    if gpu().is_none() {
        return;
    }
    // Its own device: the error must not leak into other tests.
    let gpu = Gpu::new(GpuOptions::default()).unwrap();
    let pipeline = gpu
        .pipeline(&PipelineKey::new("patch_embed", Elem::F32, Elem::F32))
        .unwrap();
    let tiny = gpu.storage_buffer("too small for a uniform", 4);
    // Binding 0 must be a uniform buffer: wgpu rejects this bind group.
    let step = gpu.step("bad", pipeline, &[&tiny, &tiny, &tiny], [1, 1, 1]);
    let err = gpu.run("a bad dispatch", &[step]).unwrap_err().to_string();
    assert!(
        err.contains("a bad dispatch") || err.contains("GPU error"),
        "{err}"
    );
}

/// Tuning times the variants of a class side by side: after one warm-up of each, rounds of
/// one run of each, so a machine that slows down mid-measurement moves them all alike; the
/// fastest run of each is its time.
#[test]
fn tuning_takes_the_variants_in_turns() {
    use std::cell::RefCell;
    let order = RefCell::new(vec![]);
    let mut runs: Vec<stepp::tune::Run> = (0..3)
        .map(|i| {
            let order = &order;
            Box::new(move || {
                order.borrow_mut().push(i);
                // variant 1 is the slow one
                std::thread::sleep(std::time::Duration::from_millis(if i == 1 {
                    12
                } else {
                    2
                }));
                Ok(())
            }) as stepp::tune::Run
        })
        .collect();
    let ms = stepp::tune::interleaved_min_ms(2, &mut runs).unwrap();
    drop(runs);
    assert_eq!(order.into_inner(), [0, 1, 2, 0, 1, 2, 0, 1, 2]);
    assert!(ms[1] > ms[0] && ms[1] > ms[2] && ms[0] >= 2.0, "{ms:?}");
}

/// Kernel tuning: `stepp tune` times every variant, keeps the fastest of each class and
/// caches the choice under the adapter's key; later runs take it from the cache, and the
/// override variables still win over it.
#[test]
fn kernel_tuning_is_measured_cached_and_overridable() {
    if gpu().is_none() {
        return;
    }
    let cache = std::env::temp_dir().join(format!("stepp-tuning-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&cache);
    let stepp = |args: &[&str], env: &[(&str, &str)]| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_stepp"));
        cmd.args(args)
            .env("XDG_CACHE_HOME", &cache)
            .env_remove("STEPP_TUNE");
        for (k, v) in env {
            cmd.env(k, v);
        }
        let o = cmd.output().unwrap();
        let text =
            String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{text}");
        text
    };
    let out = stepp(&["tune"], &[]);
    let f16 = gpu().unwrap().has_f16();
    let mut classes = vec!["matmul f32", "attention f32", "slic"];
    if f16 {
        classes.extend(["matmul f16", "attention f16"]);
    }
    for v in [
        "matmul f32 register",
        "matmul f32 tiled",
        "matmul f32 outer",
        "attention f32 split",
        "attention f32 flash",
        "slic window",
        "slic gather",
        "slic native",
    ] {
        assert!(out.contains(v), "no timing for {v}:\n{out}");
    }
    let file = cache.join("stepp/tuning.json");
    let read = || -> std::collections::BTreeMap<String, stepp::gpu::tuning::Tuning> {
        serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap()
    };
    let all = read();
    assert_eq!(all.len(), 1);
    let t = all.values().next().unwrap().sides[&448].clone();
    // The choice of each class (per precision where the speed depends on it) is the
    // fastest measured of that class.
    for class in &classes {
        let fastest = t
            .timings_ms
            .iter()
            .filter(|(k, _)| {
                k.strip_prefix(class)
                    .is_some_and(|rest| rest.starts_with(' ') && !rest[1..].contains(' '))
            })
            .min_by(|a, b| a.1.total_cmp(b.1))
            .map(|(k, _)| k[class.len() + 1..].to_string())
            .unwrap_or_else(|| panic!("no timings of {class}: {:?}", t.timings_ms));
        assert_eq!(t.choices.get(*class), Some(&fastest), "{class}");
    }
    assert_eq!(t.choices.len(), classes.len(), "{:?}", t.choices);
    assert!(
        all.keys()
            .next()
            .unwrap()
            .contains(&gpu().unwrap().info.name),
        "{:?}",
        all.keys()
    );
    check_reports_without_touching_the_cache(&cache, &file);
    // A later run takes the cached choice without measuring; an override beats it.
    let img = std::env::temp_dir().join(format!("stepp-tuning-{}.png", std::process::id()));
    std::fs::copy(fixture("preprocess/src.png"), &img).unwrap();
    let labels = cache.join("l.npy");
    let args = [
        "slic",
        "--image",
        img.to_str().unwrap(),
        "--size",
        "112",
        "--segments",
        "30",
        "--out",
        labels.to_str().unwrap(),
    ];
    // The first SLIC at 112 px measures SLIC at that size (the order can change with the
    // size), and only SLIC: no backbone runs there. The second takes it from the cache.
    let out = stepp(&args, &[]);
    assert!(
        out.contains("tuning kernels") && out.contains("at 112x112"),
        "{out}"
    );
    let side = read().values().next().unwrap().sides[&112].clone();
    assert!(
        side.choices.contains_key("slic") && !side.choices.contains_key("matmul f32"),
        "{:?}",
        side.choices
    );
    let slic_choice = side.choices["slic"].clone();
    let out = stepp(&args, &[]);
    assert!(
        !out.contains("tuning kernels"),
        "measured again despite the cache:\n{out}"
    );
    a_reader_waits_for_the_cache_lock(&cache, &file, &args);
    assert!(
        out.contains(&format!("SLIC: {slic_choice} kernel")),
        "{out}"
    );
    let other = if slic_choice == "window" {
        "gather"
    } else {
        "window"
    };
    let out = stepp(&args, &[("STEPP_SLIC", other)]);
    assert!(out.contains(&format!("SLIC: {other} kernel")), "{out}");
    // A variable naming no variant is refused, naming the ones there are.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_stepp"))
        .args(args)
        .env("XDG_CACHE_HOME", &cache)
        .env("STEPP_SLIC", "fastest")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("STEPP_SLIC=fastest: expected one of window, gather, native"),
        "{err}"
    );
    // STEPP_TUNE=off: the defaults by adapter type, nothing measured.
    let _ = std::fs::remove_dir_all(&cache);
    let out = stepp(&args, &[("STEPP_TUNE", "off")]);
    assert!(!out.contains("tuning kernels") && !file.exists(), "{out}");
    let _ = std::fs::remove_dir_all(&cache);
    let _ = std::fs::remove_file(&img);
}

/// A process reading the cache while another holds its lock (measuring, or writing)
/// waits for it instead of racing the file: `args`, a command whose kernels are cached,
/// takes `free` alone; with the lock held for longer than that, it finishes only after
/// the lock is released.
fn a_reader_waits_for_the_cache_lock(
    cache: &std::path::Path,
    file: &std::path::Path,
    args: &[&str],
) {
    let run = |args: Vec<String>, cache: std::path::PathBuf| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_stepp"))
            .args(&args)
            .env("XDG_CACHE_HOME", &cache)
            .env_remove("STEPP_TUNE")
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::time::Instant::now()
    };
    let owned: Vec<String> = args.iter().map(|a| a.to_string()).collect();
    let t0 = std::time::Instant::now();
    run(owned.clone(), cache.to_path_buf());
    let free = t0.elapsed();
    let hold = (2 * free).max(std::time::Duration::from_secs(2));
    let lock = stepp::gpu::tuning::lock_cache(file).unwrap();
    let cache2 = cache.to_path_buf();
    let child = std::thread::spawn(move || run(owned, cache2));
    std::thread::sleep(hold);
    let released = std::time::Instant::now();
    drop(lock);
    let finished = child.join().unwrap();
    assert!(
        finished > released,
        "a command taking {free:?} alone finished while the lock was held for {hold:?}"
    );
}

/// `--check` re-measures at another size and reports; it does not touch the cache.
fn check_reports_without_touching_the_cache(cache: &std::path::Path, file: &std::path::Path) {
    let before = std::fs::read(file).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_stepp"))
        .args(["tune", "--check", "--sizes", "224"])
        .env("XDG_CACHE_HOME", cache)
        .env_remove("STEPP_TUNE")
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    assert!(text.contains("at 224: fastest"), "{text}");
    assert!(
        o.status.success() != text.contains("stale:"),
        "exit status and report disagree: {text}"
    );
    assert_eq!(
        std::fs::read(file).unwrap(),
        before,
        "--check changed the cache"
    );
}

/// Cooperative matrices only where the adapter has them. Without (Mesa 25's lavapipe, no
/// VK_KHR_cooperative_matrix): `stepp adapters` says none, tuning never measures or chooses
/// a coop variant, and `STEPP_MATMUL=coop` / `STEPP_ATTENTION=coop` are errors naming the
/// missing feature. With them (Mesa 26's lavapipe in the sid root `scripts/test` makes):
/// the shapes are listed, tuning times the coop variants in the f16 classes (never f32),
/// and the overrides run, f32 storage keeping its own kernels.
#[test]
fn cooperative_kernels_are_offered_only_where_the_adapter_has_them() {
    let Some(gpu) = gpu() else { return };
    let has = gpu.coop().is_some();
    for p in [Precision::F32, Precision::F16] {
        let coop = has && p == Precision::F16;
        assert_eq!(
            MatmulKernel::candidates(&gpu, p).contains(&MatmulKernel::Coop),
            coop,
            "{p:?}"
        );
        assert_eq!(
            AttentionKernel::candidates(&gpu, p).contains(&AttentionKernel::Coop),
            coop,
            "{p:?}"
        );
    }
    let dir = std::env::temp_dir().join(format!("stepp-coop-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let stepp = |args: &[&str], env: &[(&str, &str)]| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_stepp"));
        cmd.args(args)
            .env("XDG_CACHE_HOME", &dir)
            .env_remove("STEPP_TUNE")
            .env_remove("STEPP_MATMUL")
            .env_remove("STEPP_ATTENTION");
        for (k, v) in env {
            cmd.env(k, v);
        }
        let o = cmd.output().unwrap();
        let text =
            String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
        (o.status.success(), text)
    };
    // `stepp adapters`: the line after the adapter's own
    let (ok, out) = stepp(&["adapters"], &[]);
    assert!(ok, "{out}");
    let lines: Vec<&str> = out.lines().collect();
    let at = lines
        .iter()
        .position(|l| l.starts_with(&gpu.info.name))
        .unwrap_or_else(|| panic!("{} not listed:\n{out}", gpu.info.name));
    let line = lines[at + 1];
    assert!(line.contains("cooperative matrices:"), "{out}");
    match gpu.coop() {
        Some(c) => assert!(
            line.contains("yes") && line.contains(&format!("take {}", c.describe())),
            "{line}"
        ),
        None => assert!(!line.contains("yes"), "{line}"),
    }
    // tuning at a small side (quick): the coop variants join only where the adapter has them
    let (ok, out) = stepp(&["tune", "--sizes", "112"], &[]);
    assert!(ok, "{out}");
    let file = dir.join("stepp/tuning.json");
    let all: std::collections::BTreeMap<String, stepp::gpu::tuning::Tuning> =
        serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    let m = &all.values().next().unwrap().sides[&112];
    let coop_timed: Vec<&String> = m.timings_ms.keys().filter(|k| k.contains("coop")).collect();
    let f16 = gpu.has_f16();
    let want: Vec<String> = if has && f16 {
        vec!["attention f16 coop".into(), "matmul f16 coop".into()]
    } else {
        vec![]
    };
    assert_eq!(
        coop_timed,
        want.iter().collect::<Vec<_>>(),
        "{:?}",
        m.timings_ms
    );
    for (class, choice) in &m.choices {
        assert!(
            choice != "coop" || (has && class.ends_with("f16")),
            "{class}: {choice}"
        );
    }
    // the overrides
    let img = fixture("preprocess/src.png");
    let weights = fixture("backbone/tiny_reg/model.pth");
    let npy = dir.join("f.npy");
    let features = |precision: &str, env: &[(&str, &str)]| {
        let mut env = env.to_vec();
        env.push(("STEPP_TUNE", "off"));
        stepp(
            &[
                "features",
                "--backend",
                "wgpu",
                "--image",
                img.to_str().unwrap(),
                "--weights",
                weights.to_str().unwrap(),
                "--size",
                "56",
                "--precision",
                precision,
                "--out",
                npy.to_str().unwrap(),
            ],
            &env,
        )
    };
    for var in ["STEPP_MATMUL", "STEPP_ATTENTION"] {
        for precision in ["f16", "f32"] {
            let (ok, out) = features(precision, &[(var, "coop")]);
            if has {
                assert!(ok, "{var}=coop {precision}: {out}");
                if precision == "f32" {
                    assert!(out.contains("take f16 storage"), "{out}");
                }
            } else {
                assert!(
                    !ok && out.contains(&format!("{var}=coop"))
                        && out.contains("EXPERIMENTAL_COOPERATIVE_MATRIX"),
                    "{var}=coop {precision} without cooperative matrices: {out}"
                );
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Tuning times a cooperative-matrix kernel only once it computed what the plain kernel
/// computes on this adapter. The real kernel passes that check here; one that computes
/// wrong products (injected: B read in the other layout) is refused before anything is
/// timed, so tuning can never pick it for being fast, and the coop kernels are then off on
/// that device, saying why.
#[test]
fn coop_kernels_that_disagree_with_the_plain_kernel_are_never_tuned() {
    if coop_gpu().is_none() {
        return;
    }
    let open = || Gpu::new(GpuOptions::default()).unwrap();
    let good = open();
    assert_eq!(stepp::tune::check_coop(&good), Ok(()));
    assert!(good.coop().is_some());
    let bad = std::sync::Arc::new(open());
    bad.fail_coop();
    let fresh = stepp::tune::check(&bad, &Default::default(), &[112], 0.05)
        .unwrap()
        .fresh;
    let timed: Vec<&String> = fresh[0].1.timings_ms.keys().collect();
    assert!(
        timed.iter().any(|k| k.starts_with("matmul f16 ")),
        "{timed:?}"
    );
    assert!(
        !timed.iter().any(|k| k.ends_with(" coop")),
        "a wrong coop kernel was timed: {timed:?}"
    );
    assert!(bad.coop().is_none());
    let why = bad.coop_missing().unwrap();
    assert!(why.contains("disagreed with the plain one"), "{why}");
    assert!(
        !MatmulKernel::candidates(&bad, Precision::F16).contains(&MatmulKernel::Coop)
            && !AttentionKernel::candidates(&bad, Precision::F16).contains(&AttentionKernel::Coop)
    );
}
