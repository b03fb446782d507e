//! The queue between a source of frames (a paced bag, the network) and the engine: at most
//! `depth` frames wait; when it is full the oldest waiting one is dropped and counted, so
//! the engine always works on the newest frames (depth 1: the newest frame wins, like a
//! live camera). A larger depth trades latency for losing nothing.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::Duration;

use crate::gpu::hold;

pub struct FrameQueue<T> {
    depth: usize,
    state: Mutex<State<T>>,
    wake: Condvar,
}

struct State<T> {
    waiting: VecDeque<T>,
    /// The source has finished: what is waiting is the last.
    closed: bool,
    /// The worker has stopped: offers are refused.
    stopped: bool,
    dropped: usize,
}

/// What `offer` did with a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Offer {
    Queued,
    /// Queued, and the oldest waiting frame was dropped to make room.
    QueuedDroppingOldest,
    /// The worker has stopped.
    Refused,
}

impl<T> FrameQueue<T> {
    pub fn new(depth: usize) -> FrameQueue<T> {
        FrameQueue {
            depth: depth.max(1),
            state: Mutex::new(State {
                waiting: VecDeque::new(),
                closed: false,
                stopped: false,
                dropped: 0,
            }),
            wake: Condvar::new(),
        }
    }

    pub fn offer(&self, item: T) -> Offer {
        let mut g = hold(&self.state);
        if g.stopped {
            return Offer::Refused;
        }
        let mut offer = Offer::Queued;
        if g.waiting.len() >= self.depth {
            g.waiting.pop_front();
            g.dropped += 1;
            offer = Offer::QueuedDroppingOldest;
        }
        g.waiting.push_back(item);
        self.wake.notify_one();
        offer
    }

    /// The oldest waiting frame; None once the queue is closed and empty, once it is
    /// stopped, or after `timeout` with nothing (when given).
    pub fn take(&self, timeout: Option<Duration>) -> Option<T> {
        let mut g = hold(&self.state);
        let deadline = timeout.map(|t| std::time::Instant::now() + t);
        loop {
            if g.stopped {
                return None;
            }
            if let Some(item) = g.waiting.pop_front() {
                return Some(item);
            }
            if g.closed {
                return None;
            }
            g = wait_until(&self.wake, g, deadline)?;
        }
    }

    /// The source is done; the worker drains what waits, then `take` returns None.
    pub fn close(&self) {
        hold(&self.state).closed = true;
        self.wake.notify_all();
    }

    /// The worker is done (or failed); later offers are refused.
    pub fn stop(&self) {
        hold(&self.state).stopped = true;
        self.wake.notify_all();
    }

    pub fn is_closed(&self) -> bool {
        hold(&self.state).closed
    }

    pub fn dropped(&self) -> usize {
        hold(&self.state).dropped
    }
}

/// Wait on `wake` with `g` until notified, or until `deadline` (None: no deadline); None once
/// the deadline has passed. A poisoned lock is taken as it is, as `hold` takes it. The
/// queues' `take` loops (this one's and `cameras::CameraQueue`'s) share it.
pub(crate) fn wait_until<'a, S>(
    wake: &Condvar,
    g: MutexGuard<'a, S>,
    deadline: Option<std::time::Instant>,
) -> Option<MutexGuard<'a, S>> {
    Some(match deadline {
        None => wake.wait(g).unwrap_or_else(|e| e.into_inner()),
        Some(d) => {
            let left = d.checked_duration_since(std::time::Instant::now())?;
            wake.wait_timeout(g, left)
                .unwrap_or_else(|e| e.into_inner())
                .0
        }
    })
}
