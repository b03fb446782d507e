//! The wheel's `stepp` command: `[project.scripts] stepp = "stepp._stepp:cli"` runs the Rust
//! command line (src/main.rs, compiled into this module), so that `pip install` gives the
//! `stepp` command with no Rust toolchain. It runs as the binary does: its own logger on
//! stderr, Ctrl-C and SIGTERM ending it, its exit status returned to the script.

use std::ffi::OsString;
use std::sync::OnceLock;

use pyo3::prelude::*;

// The binary's `main` is unused here; everything else is the command line itself.
#[allow(dead_code)]
#[path = "../../src/main.rs"]
mod command_line;

/// `__version__`: the version and the commit the module was built from, PEP 440's local
/// label (`0.1.0+g1a2b3c4d5e6f`, `.dirty` with local changes), as `stepp --version` says it.
pub fn version() -> String {
    let v = env!("CARGO_PKG_VERSION");
    match option_env!("STEPP_COMMIT") {
        Some(c) => match c.strip_suffix("-dirty") {
            Some(c) => format!("{v}+g{c}.dirty"),
            None => format!("{v}+g{c}"),
        },
        None => v.to_string(),
    }
}

/// Where stepp's log records go: Python's `logging` (a library in someone's program), or,
/// once the command line runs, its own logger on stderr, exactly as the binary prints. The
/// log facade takes one logger for the life of the process, so this one is installed and
/// switches.
struct Dispatch {
    python: pyo3_log::Logger,
    command_line: OnceLock<Box<dyn log::Log>>,
}

impl log::Log for Dispatch {
    fn enabled(&self, m: &log::Metadata) -> bool {
        match self.command_line.get() {
            Some(l) => l.enabled(m),
            None => self.python.enabled(m),
        }
    }

    fn log(&self, r: &log::Record) {
        match self.command_line.get() {
            Some(l) => l.log(r),
            None => self.python.log(r),
        }
    }

    fn flush(&self) {
        match self.command_line.get() {
            Some(l) => l.flush(),
            None => self.python.flush(),
        }
    }
}

static DISPATCH: OnceLock<&'static Dispatch> = OnceLock::new();

/// At import: stepp's records go to Python's `logging` (logger "stepp..."), at most debug
/// (as `pyo3_log::try_init` sets it).
pub fn install_logger() {
    DISPATCH.get_or_init(|| {
        let d: &'static Dispatch = Box::leak(Box::new(Dispatch {
            python: pyo3_log::Logger::default(),
            command_line: OnceLock::new(),
        }));
        if log::set_logger(d).is_ok() {
            log::set_max_level(log::LevelFilter::Debug);
        }
        d
    });
}

/// The `stepp` command line on `argv` (default `sys.argv`; its first item, the script,
/// names the program that runs it again): the exit status.
#[pyfunction]
#[pyo3(signature = (argv = None))]
pub fn cli(py: Python<'_>, argv: Option<Vec<OsString>>) -> PyResult<i32> {
    let mut args = match argv {
        Some(a) => a,
        None => py.import("sys")?.getattr("argv")?.extract()?,
    };
    if let Some(script) = args.first().map(std::path::PathBuf::from)
        && script.is_file()
    {
        let _ = command_line::cli::OWN_PROGRAM.set(script);
    }
    // clap's usage lines name the command, not the script's path
    match args.first_mut() {
        Some(a) => *a = "stepp".into(),
        None => args.push("stepp".into()),
    }
    // Python's SIGINT handler only sets a flag for its own loop, which does not run while
    // the command does: give Ctrl-C back its default, as the binary has it (the commands
    // that stop cleanly on it install their own handler).
    // SAFETY: resetting a signal's disposition to the default; no handler runs Rust code.
    unsafe {
        libc::signal(libc::SIGINT, libc::SIG_DFL);
    }
    if let Some(d) = DISPATCH.get() {
        let (logger, level) = command_line::cli::logger::stderr();
        if d.command_line.set(logger).is_ok() {
            log::set_max_level(level);
        }
    }
    let code = py.detach(|| {
        let ran = std::panic::catch_unwind(|| command_line::run(args));
        use std::io::Write;
        let _ = std::io::stdout().flush();
        // a panic was printed by the hook, as the binary's is; its status too
        ran.unwrap_or(101)
    });
    Ok(code)
}
