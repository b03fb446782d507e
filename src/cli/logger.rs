//! What the library reports through the `log` facade, printed the way the CLI always spoke:
//! information as plain lines on stderr, warnings and errors prefixed. `STEPP_LOG=debug`
//! (or `trace`) shows more; `STEPP_LOG=warn` only warnings and errors.

struct Stderr {
    /// The level for other crates' records: off unless STEPP_LOG asks for debug or trace.
    others: log::LevelFilter,
}

impl log::Log for Stderr {
    fn enabled(&self, m: &log::Metadata) -> bool {
        let ours = m.target() == "stepp" || m.target().starts_with("stepp::");
        m.level() <= if ours { log::max_level() } else { self.others }
    }

    fn log(&self, r: &log::Record) {
        if !self.enabled(r.metadata()) {
            return;
        }
        // a running node's records go to its /rosout too
        stepp::robot::ros::rosout::forward(r);
        match r.level() {
            log::Level::Error => eprintln!("error: {}", r.args()),
            log::Level::Warn => eprintln!("warning: {}", r.args()),
            log::Level::Info => eprintln!("{}", r.args()),
            _ => eprintln!("[{}] {}", r.target(), r.args()),
        }
    }

    fn flush(&self) {}
}

/// Install the logger once, at the start of `main` (where one is installed already, as the
/// Python module's is in the wheel's `stepp`, that one takes `stderr`'s records itself).
pub fn install() {
    let (logger, level) = stderr();
    if log::set_boxed_logger(logger).is_ok() {
        log::set_max_level(level);
    }
}

/// The command line's logger and the level it shows (STEPP_LOG).
pub fn stderr() -> (Box<dyn log::Log>, log::LevelFilter) {
    let level = match std::env::var("STEPP_LOG").as_deref() {
        Ok("trace") => log::LevelFilter::Trace,
        Ok("debug") => log::LevelFilter::Debug,
        Ok("warn") => log::LevelFilter::Warn,
        Ok("error") => log::LevelFilter::Error,
        Ok("off") => log::LevelFilter::Off,
        _ => log::LevelFilter::Info,
    };
    // Dependencies (wgpu, naga, RustDDS) are chatty even at warn on a software adapter:
    // their records show only when debugging.
    let others = match level {
        log::LevelFilter::Debug | log::LevelFilter::Trace => level,
        _ => log::LevelFilter::Off,
    };
    (Box::new(Stderr { others }), level)
}
