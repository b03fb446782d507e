//! The `stepp` command line: a table of commands. Each lives in `cli/` with its flags and a
//! `run` that calls the library; every failure prints one sentence naming what was wrong and
//! exits non-zero; outputs are written to a temporary file and renamed.

mod cli;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use cli::{image, offline, robot, tools};
use stepp::robot::ros::args::RosArgs;

#[derive(Parser)]
#[command(
    name = "stepp",
    version,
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

/// The command line, and what its `--ros-args` said (rcl's grammar; for `node` and
/// `play`). For `node`, parameters from `-p` and params files become the flags they stand
/// for, unless the flag itself is given, and the whole is parsed again (cli/ros.rs).
fn parse() -> stepp::Result<(Cli, RosArgs, Option<robot::NodeRos>)> {
    let argv: Vec<String> = std::env::args().collect();
    let (mine, ros_argv) = stepp::robot::ros::args::split(&argv);
    let ros = stepp::robot::ros::args::parse(&ros_argv)?;
    // the subcommand: the first argument that is neither a global flag nor its value
    let mut sub = None;
    let mut it = mine.iter().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--adapter" => {
                it.next();
            }
            a if a.starts_with('-') => {}
            a => {
                sub = Some(a);
                break;
            }
        }
    }
    if !ros_argv.is_empty() && !matches!(sub, Some("node" | "play")) {
        return Err(stepp::Error::Config(
            "--ros-args is for `stepp node` and `stepp play`".into(),
        ));
    }
    if sub != Some("node") {
        return Ok((Cli::parse_from(&mine), ros, None));
    }
    // first with nothing required: the flags given, and the parameters' names
    let strict = Cli::command();
    let required: Vec<String> = strict
        .find_subcommand("node")
        .unwrap()
        .get_arguments()
        .filter(|a| a.is_required_set())
        .map(|a| a.get_id().to_string())
        .collect();
    let relaxed = Cli::command().mut_subcommand("node", |c| c.mut_args(|a| a.required(false)));
    let m = relaxed.clone().get_matches_from(&mine);
    let node_cmd = relaxed.find_subcommand("node").unwrap().clone();
    let specs = cli::ros::specs(&node_cmd);
    if let Some(("node", n)) = m.subcommand() {
        let argv = cli::ros::merge(&mine, n, &specs, &ros)?;
        if n.get_flag("print_params_file") {
            let m = relaxed.get_matches_from(&argv);
            let values = cli::ros::declared(m.subcommand_matches("node").unwrap(), &specs);
            print!("{}", cli::ros::params_file(&values, &required));
            std::process::exit(0);
        }
        let m = Cli::command().get_matches_from(&argv);
        let cli = Cli::from_arg_matches(&m).unwrap_or_else(|e| e.exit());
        let n = m.subcommand_matches("node").unwrap();
        let declared = cli::ros::declared(n, &specs);
        return Ok((
            cli,
            ros.clone(),
            Some(robot::NodeRos {
                args: ros,
                declared,
            }),
        ));
    }
    Ok((Cli::parse_from(&mine), ros, None))
}

fn main() {
    cli::logger::install();
    let (cli, ros, node_ros) = match parse() {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    if let Some(l) = ros.log_level {
        log::set_max_level(l.filter());
    }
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
        Command::Node(a) => a.run(&cli.adapter, node_ros.expect("node's parameters")),
        Command::Play(a) => a.run(&ros),
        Command::Demo(a) => robot::demo(&cli.adapter, &a),
        Command::Bench(a) => a.run(&cli.adapter),
        Command::Tune(a) => tools::tune(&cli.adapter, &a),
        Command::Weights(c) => tools::weights(c),
    };
    if let Err(e) = result {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
