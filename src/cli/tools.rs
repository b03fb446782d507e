//! The machinery around the pipeline: adapters, benchmarks and the fuzzer.

use super::{WeightsArgs, gpu};
use std::path::PathBuf;
use std::sync::Arc;
use stepp::backend::BackendKind;
use stepp::gpu::{Gpu, GpuOptions, Precision};
use stepp::{Error, Result, bench};

pub fn adapters(_adapter: &Option<String>) -> Result<()> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    if adapters.is_empty() {
        println!(
            "no adapters (install a Vulkan driver, e.g. apt-get install -y mesa-vulkan-drivers)"
        );
    }
    for a in adapters {
        let i = a.get_info();
        let f16 = a.features().contains(wgpu::Features::SHADER_F16);
        let subgroups = match (i.subgroup_min_size, i.subgroup_max_size) {
            (lo, hi) if lo == hi => format!("{lo}"),
            (lo, hi) => format!("{lo}-{hi}"),
        };
        println!(
            "{} ({:?}, {:?}, driver {} {}), shader-f16: {f16}, subgroup size: {subgroups}",
            i.name, i.backend, i.device_type, i.driver, i.driver_info
        );
        println!("  cooperative matrices: {}", coop_line(&a));
    }
    Ok(())
}

/// Whether an adapter has cooperative matrices (wgpu's EXPERIMENTAL_COOPERATIVE_MATRIX, where
/// its driver enables them), every shape it reports, and which of them the coop kernels take.
fn coop_line(a: &wgpu::Adapter) -> String {
    let feature = a
        .features()
        .contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX);
    let reported = a.cooperative_matrix_properties();
    if !feature && reported.is_empty() {
        return "none (no EXPERIMENTAL_COOPERATIVE_MATRIX: the coop kernels cannot run)".into();
    }
    let shapes = stepp::gpu::CoopShape::list_reported(&reported);
    match stepp::gpu::coop_offered(a) {
        Err(why) => format!("reported, off: {why} ({shapes})"),
        Ok(usable) => match usable.first() {
            Some(c) if feature => format!("yes ({shapes}; the coop kernels take {})", c.describe()),
            _ => format!(
                "{} ({shapes}; none the coop kernels take: 8x8x8 or 16x16x16 f16, with \
                 shader-f16 and subgroups)",
                if feature {
                    "yes"
                } else {
                    "reported, feature off"
                }
            ),
        },
    }
}

#[derive(clap::Args)]
pub struct TuneArgs {
    /// Measure again at --sizes and report where the cached choice is no longer the
    /// fastest (exit 1 if so), without changing the cache.
    #[arg(long)]
    pub check: bool,
    /// Input sides to measure at (default 448) or, with --check, to check at (default
    /// 224,448,700).
    #[arg(long, value_delimiter = ',')]
    pub sizes: Option<Vec<usize>>,
}

/// `stepp tune`: measure every kernel variant now, print and cache the choice; `--check`
/// compares the cached choice with fresh measurements at other sizes.
pub fn tune(adapter: &Option<String>, args: &TuneArgs) -> Result<()> {
    let gpu = Arc::new(Gpu::new(GpuOptions {
        adapter: adapter.clone(),
        ..Default::default()
    })?);
    println!("adapter: {}", gpu.describe());
    for &s in args.sizes.iter().flatten() {
        stepp::features::vit::check_input_size(s, s)?;
    }
    if args.check {
        let sizes = args.sizes.clone().unwrap_or_else(|| vec![224, 448, 700]);
        return tune_check(&gpu, &sizes);
    }
    let sides = args
        .sizes
        .clone()
        .unwrap_or_else(|| vec![stepp::gpu::tuning::DEFAULT_SIDE]);
    let (t, path) = stepp::tune::remeasure(&gpu, &sides)?;
    for side in &sides {
        let m = &t.sides[side];
        for (variant, ms) in &m.timings_ms {
            println!("{side}x{side} {variant:<24} {ms:9.2} ms");
        }
        println!("fastest at {side}x{side}: {}", choices(m));
    }
    match path {
        Some(p) => println!("cached in {} (key: {})", p.display(), t.key),
        None => println!("not cached: no HOME or XDG_CACHE_HOME"),
    }
    Ok(())
}

fn choices(m: &stepp::gpu::tuning::Measured) -> String {
    let v: Vec<String> = m.choices.iter().map(|(c, v)| format!("{c} {v}")).collect();
    v.join(", ")
}

fn tune_check(gpu: &Arc<Gpu>, sizes: &[usize]) -> Result<()> {
    let Some(cached) = stepp::tune::cached(gpu) else {
        return Err(Error::Unavailable(format!(
            "no cached tuning for '{}': run `stepp tune` first",
            gpu.info.name
        )));
    };
    for (side, m) in &cached.sides {
        println!("cached at {side}x{side}: {}", choices(m));
    }
    let stepp::tune::Check { stale, fresh } = stepp::tune::check(gpu, &cached, sizes, 0.05)?;
    for (size, m) in &fresh {
        println!("at {size}: fastest {}", choices(m));
    }
    if stale.is_empty() {
        println!("the cached choice is the fastest (within 5%) at every size checked");
        return Ok(());
    }
    for s in &stale {
        println!(
            "stale: {} at {}: cached {} is {:.2}x slower than {}",
            s.class, s.size, s.cached, s.slowdown, s.fastest
        );
    }
    Err(Error::Input(format!(
        "the cached kernel choice is no longer the fastest for {} class(es); run `stepp tune` to re-measure",
        stale.len()
    )))
}

#[derive(clap::Args)]
pub struct BenchArgs {
    #[command(flatten)]
    pub weights: WeightsArgs,
    #[arg(long, value_delimiter = ',', default_value = "wgpu,onnx")]
    pub backends: Vec<BackendKind>,
    #[arg(long, value_delimiter = ',', default_value = "224,448,700")]
    pub sizes: Vec<usize>,
    #[arg(long, value_delimiter = ',', default_value = "f16,f32")]
    pub precision: Vec<Precision>,
    #[arg(long, default_value_t = 3)]
    pub frames: usize,
    /// Per-kernel GPU times (timestamp queries) for each size.
    #[arg(long)]
    pub profile: bool,
    /// Sizes (of --sizes) at which two frames batched are timed against two in turn, per
    /// backend (0: at none).
    #[arg(long, value_delimiter = ',', default_value = "224,448")]
    pub batch_sizes: Vec<usize>,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

impl BenchArgs {
    pub fn run(self, adapter: &Option<String>) -> Result<()> {
        let BenchArgs {
            weights,
            backends,
            sizes,
            precision,
            frames,
            profile,
            batch_sizes,
            json,
        } = self;
        let (w, label) = weights.load()?;
        for &s in &sizes {
            stepp::features::vit::check_input_size(s, s)?;
        }
        let report = bench::run(
            gpu(adapter)?,
            &std::sync::Arc::new(w),
            &label,
            &bench::BenchOptions {
                sizes,
                precisions: precision,
                frames,
                profile,
                backends,
                batch_sizes,
            },
            &mut super::progress::Bars::default(),
        )?;
        if let Some(p) = json {
            let mut report = report;
            // what makes the file a results file (benches/results/, the book's tables)
            report["machine"] = serde_json::json!(machine());
            report["date"] = serde_json::json!(utc_date(std::time::SystemTime::now()));
            report["command"] = serde_json::json!(command_line());
            stepp::io::write_atomic(
                &p,
                serde_json::to_string_pretty(&report).unwrap().as_bytes(),
            )?;
        }
        Ok(())
    }
}

/// The CPU this ran on, as the book's tables name it: the model and the cores the process
/// may use (the adapter and driver are the report's own fields).
fn machine() -> String {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|c| {
            c.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, m)| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    format!("{model}, {cores} cores")
}

/// The command as typed (the program's name shortened to `stepp`), so that the run can be
/// repeated from the results file.
fn command_line() -> String {
    let mut args: Vec<String> = std::env::args().collect();
    if let Some(first) = args.first_mut() {
        *first = "stepp".into();
    }
    args.join(" ")
}

/// A time's UTC date, YYYY-MM-DD (days since 1970 to the civil calendar, Hinnant's
/// algorithm: no dependency for one date).
fn utc_date(t: std::time::SystemTime) -> String {
    let secs = t
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let z = (secs / 86_400) as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}")
}

#[cfg(test)]
mod tests {
    #[test]
    fn utc_dates_across_leap_years_and_month_ends() {
        let at = |s| super::utc_date(std::time::UNIX_EPOCH + std::time::Duration::from_secs(s));
        assert_eq!(at(0), "1970-01-01");
        assert_eq!(at(951_782_400), "2000-02-29");
        assert_eq!(at(951_868_799), "2000-02-29");
        assert_eq!(at(951_868_800), "2000-03-01");
        assert_eq!(at(1_798_675_200), "2026-12-31");
        assert_eq!(at(1_798_761_600), "2027-01-01");
    }
}

#[derive(clap::Args)]
pub struct FuzzArgs {
    /// Comma-separated targets, or "all": pth, pickle, safetensors, npy, mcap, cdr, image, dataset, tum, config, stream.
    #[arg(long, value_delimiter = ',', default_value = "all")]
    pub targets: Vec<String>,
    /// Executions per target.
    #[arg(long, default_value_t = 10_000)]
    pub execs: u64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Address-space cap of each target's process, MiB.
    #[arg(long, default_value_t = 2048)]
    pub mem_mb: u64,
    /// An execution slower than this fails the campaign, ms.
    #[arg(long, default_value_t = 1000.0)]
    pub slow_ms: f64,
    /// An execution running this long is killed as hung, s.
    #[arg(long, default_value_t = 30.0)]
    pub hang_s: f64,
    /// Folder for failing inputs.
    #[arg(long, default_value = "fuzz-crashes")]
    pub crashes: PathBuf,
    /// Write the reports as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// TARGET:INDEX: write that input of the campaign (--seed) to --out instead of fuzzing.
    #[arg(long, requires = "out")]
    pub replay: Option<String>,
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long, hide = true)]
    pub child: bool,
    #[arg(long, hide = true)]
    pub progress_file: Option<PathBuf>,
}

pub fn fuzz(a: FuzzArgs) -> Result<()> {
    use stepp::fuzz;
    let all: Vec<String> = fuzz::targets().iter().map(|t| t.name.to_string()).collect();
    let targets = if a.targets.iter().any(|t| t == "all") {
        all
    } else {
        a.targets.clone()
    };
    if a.child {
        let progress = a
            .progress_file
            .as_deref()
            .ok_or_else(|| Error::Config("--child needs --progress-file".into()))?;
        return super::fuzz_child::child(
            &targets[0],
            a.execs,
            a.seed,
            a.slow_ms,
            a.hang_s,
            progress,
        );
    }
    if let Some(r) = &a.replay {
        let (name, index) = r
            .split_once(':')
            .and_then(|(n, i)| Some((n, i.parse::<u64>().ok()?)))
            .ok_or_else(|| Error::Config(format!("--replay '{r}': expected TARGET:INDEX")))?;
        let target = fuzz::targets()
            .into_iter()
            .find(|t| t.name == name)
            .ok_or_else(|| Error::Config(format!("unknown fuzz target '{name}'")))?;
        let out = a.out.as_deref().expect("clap requires --out");
        stepp::io::write_atomic(out, &fuzz::input(name, &(target.seeds)(), a.seed, index))?;
        eprintln!(
            "wrote input {index} of {name} (seed {}) to {}",
            a.seed,
            out.display()
        );
        return Ok(());
    }
    let exe = super::own_program()?;
    let opts = fuzz::Options {
        targets,
        execs: a.execs,
        seed: a.seed,
        mem_mb: a.mem_mb,
        slow_ms: a.slow_ms,
        hang_s: a.hang_s,
        crashes: Some(a.crashes.clone()),
        quiet: false,
    };
    eprintln!(
        "fuzzing {} target(s), {} executions each, seed {}, memory cap {} MiB per target",
        opts.targets.len(),
        opts.execs,
        opts.seed,
        opts.mem_mb
    );
    let reports = fuzz::supervise(&exe, &opts)?;
    println!(
        "| target | executions | refused | accepted | panics | aborts/hangs | slowest ms | peak RSS MiB | execs/s |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for r in &reports {
        println!(
            "| {} | {} | {} | {} | {} | {} | {:.1} | {:.0} | {} |",
            r.target,
            r.execs,
            r.refused,
            r.accepted,
            r.panics.len(),
            r.died.as_deref().unwrap_or("0"),
            r.max_exec_ms,
            r.peak_rss_kib as f64 / 1024.0,
            if r.seconds > 0.0 {
                format!("{:.0}", r.execs as f64 / r.seconds)
            } else {
                "-".into()
            }
        );
        for (i, m) in r.panics.iter().take(3) {
            println!("  panic at input {i}: {m}");
        }
        for (i, ms) in r.slow.iter().take(3) {
            println!("  slow input {i}: {ms:.0} ms");
        }
    }
    if let Some(p) = &a.json {
        stepp::io::write_atomic(
            p,
            serde_json::to_string_pretty(&reports).unwrap().as_bytes(),
        )?;
    }
    let bad: Vec<&str> = reports
        .iter()
        .filter(|r| !r.clean())
        .map(|r| r.target.as_str())
        .collect();
    if !bad.is_empty() {
        return Err(Error::Input(format!(
            "fuzzing found failures in {}; failing inputs are in {} (replay one with --replay TARGET:INDEX --out F)",
            bad.join(", "),
            a.crashes.display()
        )));
    }
    Ok(())
}

#[derive(clap::Subcommand)]
pub enum WeightsCommand {
    /// The weight files the manifest knows: kind, files, where present, sha256 pinned.
    List,
    /// Download weights (default: dinov2_vits14 and stepp-all) over HTTPS, resumable, checked
    /// (each file's size, the loader's shape checks, each file's sha256 where pinned), into
    /// --dir.
    Fetch(FetchArgs),
}

#[derive(clap::Args)]
pub struct FetchArgs {
    /// Manifest names (see `stepp weights list`).
    pub names: Vec<String>,
    /// Destination folder (default: $STEPP_WEIGHTS_DIR, else weights/).
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// Replace each URL's scheme and host, keeping its path (default: $STEPP_WEIGHTS_MIRROR).
    #[arg(long)]
    pub mirror: Option<String>,
    /// Seconds to wait for a connection or a response.
    #[arg(long, default_value_t = 20.0)]
    pub timeout_s: f64,
    /// A manifest to read instead of the built-in weights/manifest.json (same format), for
    /// mirrors that hold other files.
    #[arg(long)]
    pub manifest: Option<PathBuf>,
}

/// Seconds without a byte after which a download counts as stalled.
const DEFAULT_STALL_S: f64 = 30.0;

pub fn weights(cmd: WeightsCommand) -> Result<()> {
    use stepp::weights::manifest;
    match cmd {
        WeightsCommand::List => {
            println!(
                "{:<24} {:<12} {:<9} {:<7} files",
                "name", "kind", "present", "sha256"
            );
            for e in manifest::entries() {
                let kind = match e.kind {
                    manifest::Kind::Backbone => "backbone",
                    manifest::Kind::Autoencoder => "autoencoder",
                };
                let here = manifest::present(&e);
                let files: Vec<&str> = e.download.iter().map(|d| d.file.as_str()).collect();
                println!(
                    "{:<24} {:<12} {:<9} {:<7} {}{}",
                    e.name,
                    kind,
                    if here.is_some() { "yes" } else { "missing" },
                    if e.download.iter().any(|d| d.sha256.is_some()) {
                        "pinned"
                    } else {
                        "-"
                    },
                    files.join(", "),
                    here.map_or(String::new(), |d| format!("  (in {})", d.display()))
                );
            }
            println!("`stepp weights fetch NAME...` downloads them into weights/ (or --dir).");
            Ok(())
        }
        WeightsCommand::Fetch(a) => {
            if !(a.timeout_s.is_finite() && a.timeout_s > 0.0) {
                return Err(Error::Config(format!(
                    "--timeout-s {} must be a positive number of seconds",
                    a.timeout_s
                )));
            }
            let stall_s = match std::env::var("STEPP_FETCH_STALL_S") {
                Ok(v) => v
                    .trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|s| s.is_finite() && *s > 0.0)
                    .ok_or_else(|| {
                        Error::Config(format!(
                            "STEPP_FETCH_STALL_S={v} must be a positive number of seconds"
                        ))
                    })?,
                Err(_) => DEFAULT_STALL_S,
            };
            let names: Vec<String> = if a.names.is_empty() {
                manifest::DEFAULT_FETCH
                    .iter()
                    .map(|s| s.to_string())
                    .collect()
            } else {
                a.names.clone()
            };
            let known = match &a.manifest {
                Some(path) => manifest::entries_in(path)?,
                None => manifest::entries(),
            };
            let entries = manifest::find(&known, &names)?;
            let opts = stepp::weights::fetch::FetchOptions {
                dir: manifest::fetch_dir(a.dir.as_deref()),
                mirror: a.mirror.clone().or_else(|| {
                    std::env::var("STEPP_WEIGHTS_MIRROR")
                        .ok()
                        .filter(|m| !m.is_empty())
                }),
                timeout: std::time::Duration::from_secs_f64(a.timeout_s),
                stall: std::time::Duration::from_secs_f64(stall_s),
                attempts: 3,
            };
            for e in &entries {
                let mut bar: Option<(String, super::progress::Progress)> = None;
                let quiet = super::progress::is_quiet();
                let got = stepp::weights::fetch::fetch(
                    e,
                    &opts,
                    &mut |line| {
                        if !quiet {
                            eprintln!("{line}");
                        }
                    },
                    &mut |file, done, total| {
                        if bar.as_ref().is_none_or(|(f, _)| f != file) {
                            bar = Some((
                                file.to_string(),
                                super::progress::Progress::new(file, total, true, quiet),
                            ));
                        }
                        if let Some((_, p)) = &mut bar {
                            p.set(done, total);
                        }
                    },
                )?;
                if let Some((_, p)) = bar {
                    p.finish();
                }
                for (path, len, sha) in &got.files {
                    println!(
                        "{}: {} ({len} bytes{}) sha256 {sha}{}",
                        got.name,
                        path.display(),
                        if got.resumed_bytes > 0 {
                            format!(", {} resumed", got.resumed_bytes)
                        } else {
                            String::new()
                        },
                        if got.already_present {
                            " (already present, checked)"
                        } else {
                            ""
                        }
                    );
                }
            }
            Ok(())
        }
    }
}
