//! Supervised workers: every long-lived thread of the node (the engine, the publisher, the
//! adaptation trainer, the readers) runs its work a unit at a time (a frame, a message, a
//! step) under `guard`, so a panic in one unit is caught, counted as that unit's failure,
//! and the worker goes on; a worker that keeps panicking ends the node through the same
//! `--max-failures` streak as any other failure. A thread that died anyway would leave the
//! node alive and silent; the node checks for that too (`robot::live`).
//!
//! The named `point`s in the workers are where tests reach in, deliberately: the
//! environment's `STEPP_FAULT_PANIC` (`engine:3`, `publisher:5+`, comma-separated: the
//! N-th pass through that point panics, `+` that one and every later) makes a worker
//! panic in a child process under test, as `STEPP_FAULT_GPU_WAIT` fails the GPU; and
//! `set_test_hook` runs a test's code at a point in this process. Neither can happen by
//! accident: with the variable unset and no hook set, a point is two atomic loads.

use std::collections::HashMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use crate::gpu::hold;

/// The points the workers pass, by name (what `STEPP_FAULT_PANIC` may name).
pub const POINTS: [&str; 5] = ["engine", "publisher", "trainer", "reader", "calibration"];

/// `f`, with a panic in it caught: Err(the panic's message). The caller counts it as the
/// failure of the unit `f` did and goes on (what `f` shared is left as the panic left it:
/// the node's state is behind locks that `hold` takes again, and each unit starts anew).
pub fn guard<T>(f: impl FnOnce() -> T) -> std::result::Result<T, String> {
    catch_unwind(AssertUnwindSafe(f)).map_err(|p| panic_message(p.as_ref()))
}

/// A panic's payload as text (a `&str` or `String` message; anything else said as such).
pub fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic with no message".into()
    }
}

/// One `STEPP_FAULT_PANIC` entry: the `at`-th pass through `point` (and every later one,
/// `onwards`) panics.
#[derive(Clone, Debug, PartialEq)]
pub struct InjectedPanic {
    pub point: String,
    pub at: u64,
    pub onwards: bool,
}

/// `STEPP_FAULT_PANIC`'s entries; an entry that is not `POINT:N[+]` with a known point is
/// an error naming it (a typo must not make a fault test pass by injecting nothing).
pub fn parse_injected(spec: &str) -> crate::Result<Vec<InjectedPanic>> {
    let mut out = vec![];
    for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let bad = || {
            crate::Error::Config(format!(
                "STEPP_FAULT_PANIC: '{item}' is not POINT:N or POINT:N+ (points: {})",
                POINTS.join(", ")
            ))
        };
        let (point, n) = item.split_once(':').ok_or_else(bad)?;
        let (n, onwards) = match n.strip_suffix('+') {
            Some(n) => (n, true),
            None => (n, false),
        };
        let at: u64 = n.parse().map_err(|_| bad())?;
        if !POINTS.contains(&point) || at == 0 {
            return Err(bad());
        }
        out.push(InjectedPanic {
            point: point.into(),
            at,
            onwards,
        });
    }
    Ok(out)
}

type Hook = Arc<dyn Fn() + Send + Sync>;

/// What the points do besides counting: injected panics and tests' hooks.
struct Faults {
    panics: Vec<InjectedPanic>,
    passes: HashMap<&'static str, u64>,
    hooks: Vec<(&'static str, Hook)>,
}

/// Set once anything could happen at a point (the variable was set, a hook was added).
static ARMED: AtomicBool = AtomicBool::new(false);

fn faults() -> &'static Mutex<Faults> {
    static FAULTS: OnceLock<Mutex<Faults>> = OnceLock::new();
    FAULTS.get_or_init(|| {
        let panics = match std::env::var("STEPP_FAULT_PANIC") {
            Ok(v) => parse_injected(&v).unwrap_or_else(|e| {
                log::warn!("{e}: no panic is injected");
                vec![]
            }),
            Err(_) => vec![],
        };
        if !panics.is_empty() {
            ARMED.store(true, Ordering::Relaxed);
        }
        Mutex::new(Faults {
            panics,
            passes: HashMap::new(),
            hooks: vec![],
        })
    })
}

/// Read `STEPP_FAULT_PANIC` now (the node does at its start, so that a malformed value is
/// said before the first frame, not at the first pass).
pub fn arm_from_env() -> crate::Result<()> {
    if let Ok(v) = std::env::var("STEPP_FAULT_PANIC") {
        parse_injected(&v)?;
    }
    faults();
    Ok(())
}

/// Run `f` each time a worker passes `point` in this process (tests only: to hold a worker
/// at a known place, or look at what it holds there). Stays until `clear_test_hooks`.
pub fn set_test_hook(point: &'static str, f: impl Fn() + Send + Sync + 'static) {
    hold(faults()).hooks.push((point, Arc::new(f)));
    ARMED.store(true, Ordering::Relaxed);
}

/// Remove every hook `set_test_hook` set.
pub fn clear_test_hooks() {
    hold(faults()).hooks.clear();
}

/// A worker passes `point`: the hooks set for it run, and an injected panic fires here.
pub fn point(point: &'static str) {
    let faults = faults(); // read from the environment at the first pass
    if !ARMED.load(Ordering::Relaxed) {
        return;
    }
    let (hooks, fire) = {
        let mut f = hold(faults);
        let n = {
            let c = f.passes.entry(point).or_default();
            *c += 1;
            *c
        };
        let fire = f
            .panics
            .iter()
            .any(|p| p.point == point && (p.at == n || (p.onwards && n > p.at)));
        let hooks: Vec<Hook> = f
            .hooks
            .iter()
            .filter(|h| h.0 == point)
            .map(|h| h.1.clone())
            .collect();
        (hooks, fire.then_some(n))
    };
    for h in hooks {
        h();
    }
    if let Some(n) = fire {
        panic!("injected by STEPP_FAULT_PANIC ({point}, pass {n})");
    }
}
