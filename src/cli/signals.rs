//! The process's signals, owned by the binary (the library takes a stop flag): the first
//! SIGINT or SIGTERM asks a long command to stop (the node finishes the frame in progress
//! and prints its summary); a second one exits at once.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);
static SIGNALS: AtomicUsize = AtomicUsize::new(0);

/// Install the handlers; the returned flag is set by the first signal.
pub fn stop_on_signals() -> &'static AtomicBool {
    #[cfg(unix)]
    {
        extern "C" fn on_signal(_: libc::c_int) {
            STOP.store(true, Ordering::Relaxed);
            if SIGNALS.fetch_add(1, Ordering::Relaxed) >= 1 {
                // SAFETY: _exit is async-signal-safe; nothing else runs here.
                unsafe { libc::_exit(130) };
            }
        }
        // SAFETY: the handler only touches atomics and calls _exit, both async-signal-safe.
        unsafe {
            libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
            libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
        }
    }
    &STOP
}

/// A closed stdout ends the command quietly, as it does any Unix tool (`stepp weights list |
/// head -1`, `| grep -q`): Rust ignores SIGPIPE, so the next `println!` after the reader
/// left panicked with "failed printing to stdout: Broken pipe" and a backtrace. The
/// default disposition ends the process on that write, with the shell's status 141.
pub fn end_quietly_on_a_closed_pipe() {
    #[cfg(unix)]
    // SAFETY: resetting a signal's disposition to the default; no handler runs.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// Panics as the node says them: one line each, the message and where (its workers are
/// supervised: the node also says each worker's first panic with the frame it was on, and
/// goes on). The default hook's backtrace, with `RUST_BACKTRACE` set, takes seconds to
/// resolve on the panicking thread while that worker stands still (the reader's holds
/// the world: images then pile up unpaired); `STEPP_LOG=debug` still prints it.
pub fn panics_in_one_line() {
    if std::env::var("STEPP_LOG").is_ok_and(|v| v == "debug" || v == "trace") {
        return;
    }
    std::panic::set_hook(Box::new(|info| {
        let at = info
            .location()
            .map_or(String::new(), |l| format!(" at {}:{}", l.file(), l.line()));
        let thread = std::thread::current();
        let name = thread.name().unwrap_or("a worker");
        eprintln!(
            "panic in {name}{at}: {}",
            stepp::robot::supervise::panic_message(info.payload())
        );
    }));
}
