//! The `stepp` command line: a table of commands. Each lives in `cli/` with its flags and a
//! `run` that calls the library; every failure prints one sentence naming what was wrong and
//! exits non-zero; outputs are written to a temporary file and renamed. `run` is the whole
//! command line: the Python wheel's `stepp` command compiles this file into its module
//! (python/src/cli.rs) and calls it.

// public for the wheel, whose module compiles this file (python/src/cli.rs)
pub mod cli;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use cli::{image, offline, robot, tools};
use stepp::robot::ros::args::RosArgs;

#[derive(Parser)]
#[command(
    name = "stepp",
    version = version(),
    about = "STEPP traversability estimation on wgpu"
)]
struct Cli {
    /// Adapter to use (substring of its name; also STEPP_ADAPTER).
    #[arg(long, global = true)]
    adapter: Option<String>,
    /// No progress bars or progress lines (results and errors are still printed).
    #[arg(long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the GPU adapters wgpu can see.
    Adapters,
    /// Fuzz every file reader: mutated inputs, each target in a child process under a memory
    /// cap; fails (exit 1) on any panic, abort, hang or slow input, writing it to --crashes.
    Fuzz(tools::FuzzArgs),
    /// DINOv2 patch features of one image, as float32 (H/14, W/14, D) .npy.
    Features(image::FeaturesArgs),
    /// Write the backbone as an ONNX graph for one input size (position embeddings baked in).
    ExportOnnx(image::ExportOnnxArgs),
    /// SLIC superpixels of one image: int32 (S, S) labels 0..n-1 as .npy.
    Slic(image::SlicArgs),
    /// Reconstruction errors of (N, D) float32 features under an autoencoder checkpoint.
    Score(image::ScoreArgs),
    /// The traversability cost image of one camera image.
    Infer(image::InferArgs),
    /// Render a synthetic walk (trail, grass, obstacles, water) to a ROS 2 MCAP.
    Synth(offline::SynthArgs),
    /// Topics, types, counts, rates and time range of a bag.
    Inspect(offline::InspectArgs),
    /// Project each image's future walked path into it (JSON; optional previews).
    Path(offline::PathArgs),
    /// Build a training set: features of the superpixels each image's future path touches.
    Extract(offline::ExtractArgs),
    /// Train the autoencoder on one or more datasets.
    Train(offline::TrainArgs),
    /// Accuracy, IoU, precision and recall against labelled masks, per threshold.
    Eval(offline::EvalArgs),
    /// A recorded walk in, cost images and pointclouds for the planner out (ROS 2 MCAP).
    Run(Box<robot::RunArgs>),
    /// The live system on a ROS 2 network: camera, depth, odometry and TF in; cost images and
    /// pointclouds for the planner out (no ROS installation needed).
    Node(Box<robot::NodeArgs>),
    /// Publish a bag's messages onto the ROS 2 network at the recorded rate (`ros2 bag play`).
    Play(robot::PlayArgs),
    /// The whole story on a fresh machine: synthesise a walk, train on its first part, run
    /// on the rest, and report.
    Demo(robot::DemoArgs),
    /// Weight files: `list` what the manifest knows, `fetch` downloads them.
    #[command(subcommand)]
    Weights(tools::WeightsCommand),
    /// Backbone ms per image and GFLOP/s beside the engine's best matmul, in one run.
    Bench(tools::BenchArgs),
    /// Time every kernel variant on this adapter, keep the fastest of each and cache the
    /// choice (done on an adapter's first use anyway; this re-measures); `--check` compares
    /// the cached choice with fresh measurements at other sizes.
    Tune(tools::TuneArgs),
}

fn main() {
    let code = run(std::env::args_os());
    if code != 0 {
        std::process::exit(code);
    }
}

/// The version `--version` says: with the commit where the build recorded one (the wheel's
/// build does, python/build.rs: "0.1.0 (commit 1a2b3c4d5e6f)").
fn version() -> &'static str {
    match option_env!("STEPP_COMMIT") {
        Some(commit) => {
            let (commit, dirty) = match commit.strip_suffix("-dirty") {
                Some(c) => (c, ", with local changes"),
                None => (commit, ""),
            };
            let line = format!("{} (commit {commit}{dirty})", env!("CARGO_PKG_VERSION"));
            Box::leak(line.into_boxed_str())
        }
        None => env!("CARGO_PKG_VERSION"),
    }
}

/// What a command line said: the command, its `--ros-args` (rcl's grammar; for `node`
/// and `play`) and, for `node`, its parameters as resolved.
struct Parsed {
    cli: Cli,
    ros: RosArgs,
    node: Option<robot::NodeRos>,
}

/// Why parsing ended without a command: clap's error (its own message and status), a
/// sentence (status 1), or a request answered (printed; status 0).
enum Stop {
    Clap(clap::Error),
    Error(stepp::Error),
    Done,
}

impl From<clap::Error> for Stop {
    fn from(e: clap::Error) -> Stop {
        Stop::Clap(e)
    }
}

impl From<stepp::Error> for Stop {
    fn from(e: stepp::Error) -> Stop {
        Stop::Error(e)
    }
}

/// The subcommand: the first argument after the program that is neither a global flag
/// nor its value.
fn subcommand(argv: &[String]) -> Option<&str> {
    let mut it = argv.iter().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--adapter" => {
                it.next();
            }
            a if a.starts_with('-') => {}
            a => return Some(a),
        }
    }
    None
}

/// The command line, ROS arguments set apart. For `node`, parameters from `-p` and params
/// files become the flags they stand for, unless the flag itself is given, and the whole
/// is parsed again (cli/ros.rs).
fn parse(argv: &[String]) -> Result<Parsed, Stop> {
    let (mine, ros_argv) = stepp::robot::ros::args::split(argv);
    let sub = subcommand(&mine);
    if !ros_argv.is_empty() && !matches!(sub, Some("node" | "play")) {
        return Err(Stop::Error(stepp::Error::Config(
            "--ros-args is for `stepp node` and `stepp play`".into(),
        )));
    }
    if sub != Some("node") {
        let cli = Cli::try_parse_from(&mine)?;
        let ros = stepp::robot::ros::args::parse(&ros_argv)?;
        return Ok(Parsed {
            cli,
            ros,
            node: None,
        });
    }
    let ros = stepp::robot::ros::args::parse(&ros_argv)?;
    let required: Vec<String> = Cli::command()
        .find_subcommand("node")
        .map(|n| {
            n.get_arguments()
                .filter(|a| a.is_required_set())
                .map(|a| a.get_id().to_string())
                .collect()
        })
        .unwrap_or_default();
    // first with nothing required: the flags given, and the parameters' names
    let relaxed = Cli::command().mut_subcommand("node", |c| c.mut_args(|a| a.required(false)));
    let m = relaxed.clone().try_get_matches_from(&mine)?;
    let specs = relaxed
        .find_subcommand("node")
        .map(cli::ros::specs)
        .unwrap_or_default();
    let Some(("node", n)) = m.subcommand() else {
        // --help, --version
        return Ok(Parsed {
            cli: Cli::try_parse_from(&mine)?,
            ros,
            node: None,
        });
    };
    let merged = cli::ros::merge(&mine, n, &specs, &ros)?;
    if n.get_flag("print_params_file") {
        let m = relaxed.try_get_matches_from(&merged)?;
        if let Some(n) = m.subcommand_matches("node") {
            print!(
                "{}",
                cli::ros::params_file(&cli::ros::declared(n, &specs), &required)
            );
        }
        return Err(Stop::Done);
    }
    let m = Cli::command().try_get_matches_from(&merged)?;
    let cli = Cli::from_arg_matches(&m)?;
    let declared = m
        .subcommand_matches("node")
        .map(|n| cli::ros::declared(n, &specs))
        .unwrap_or_default();
    Ok(Parsed {
        cli,
        ros: ros.clone(),
        node: Some(robot::NodeRos {
            args: ros,
            declared,
        }),
    })
}

/// The command line on `args` (the program's name first): its exit status (0, 1 for an
/// error, said in one sentence; clap's own for bad arguments, 0 for --help and --version).
pub fn run(args: impl IntoIterator<Item = std::ffi::OsString>) -> i32 {
    let args: Vec<std::ffi::OsString> = args.into_iter().collect();
    let utf8: Option<Vec<String>> = args.iter().map(|a| a.to_str().map(String::from)).collect();
    let parsed = match utf8 {
        Some(argv) => parse(&argv),
        // an argument that is not UTF-8 (a path): no ROS arguments to find, clap alone
        None => Cli::try_parse_from(&args)
            .map_err(Stop::Clap)
            .map(|cli| Parsed {
                cli,
                ros: RosArgs::default(),
                node: None,
            }),
    };
    let Parsed { cli, ros, node } = match parsed {
        Ok(p) => p,
        Err(Stop::Clap(e)) => {
            let _ = e.print();
            return e.exit_code();
        }
        Err(Stop::Error(e)) => {
            eprintln!("error: {e}");
            return 1;
        }
        Err(Stop::Done) => return 0,
    };
    cli::logger::install();
    if let Some(l) = ros.log_level {
        log::set_max_level(l.filter());
    }
    cli::signals::end_quietly_on_a_closed_pipe();
    cli::progress::set_quiet(cli.quiet);
    let result = match cli.command {
        Command::Adapters => tools::adapters(&cli.adapter),
        Command::Fuzz(a) => tools::fuzz(a),
        Command::Features(a) => a.run(&cli.adapter),
        Command::ExportOnnx(a) => a.run(&cli.adapter),
        Command::Slic(a) => a.run(&cli.adapter),
        Command::Score(a) => a.run(&cli.adapter),
        Command::Infer(a) => a.run(&cli.adapter),
        Command::Synth(a) => a.run(&cli.adapter),
        Command::Inspect(a) => a.run(&cli.adapter),
        Command::Path(a) => a.run(&cli.adapter),
        Command::Extract(a) => a.run(&cli.adapter),
        Command::Train(a) => a.run(&cli.adapter),
        Command::Eval(a) => a.run(&cli.adapter),
        Command::Run(a) => a.run(&cli.adapter),
        Command::Node(a) => match node {
            Some(ros) => a.run(&cli.adapter, ros),
            None => Err(stepp::Error::Config(
                "node's parameters were not resolved".into(),
            )),
        },
        Command::Play(a) => a.run(&ros),
        Command::Demo(a) => robot::demo(&cli.adapter, &a),
        Command::Bench(a) => a.run(&cli.adapter),
        Command::Tune(a) => tools::tune(&cli.adapter, &a),
        Command::Weights(c) => tools::weights(c),
    };
    match result {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("error: {e}");
            1
        }
    }
}
