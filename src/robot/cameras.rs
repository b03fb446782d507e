//! Several cameras, one engine: each camera's name (and so its output topics), and the
//! scheduler that shares the engine between them. The engine serves the newest frame of
//! each camera in turn (weighted round-robin): a camera's older frames are dropped when a
//! newer one arrives, as with one camera, and no camera waits while another is served
//! twice, however fast each publishes.

use std::sync::{Condvar, Mutex};
use std::time::Duration;

use crate::error::{Error, Result};
use crate::gpu::hold;

use super::queue::wait_until;

/// A camera's default name: its image topic's first segment (`/front/color/image_raw`
/// -> `front`, `/camera/color/image_raw` -> `camera`); a topic of one segment is its name.
pub fn default_name(image_topic: &str) -> String {
    image_topic
        .trim_start_matches(['~', '/'])
        .split('/')
        .find(|s| !s.is_empty())
        .unwrap_or("camera")
        .to_string()
}

/// The cameras' names: `given` (`--camera-name`, one per image topic, in order), else each
/// image topic's first segment. A name must be a ROS name token (it becomes a topic's
/// segment) and unique.
pub fn camera_names(image_topics: &[String], given: &[String]) -> Result<Vec<String>> {
    if !given.is_empty() && given.len() != image_topics.len() {
        return Err(Error::Config(format!(
            "{} --camera-name for {} --image-topic: give one name per camera, in the same order",
            given.len(),
            image_topics.len()
        )));
    }
    let names: Vec<String> = match given.is_empty() {
        true => image_topics.iter().map(|t| default_name(t)).collect(),
        false => given.to_vec(),
    };
    for (i, n) in names.iter().enumerate() {
        let token = n
            .chars()
            .next()
            .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
            && n.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
        if !token {
            return Err(Error::Config(format!(
                "camera name '{n}' (of {}) is not a ROS name token (a letter or _, then letters, digits, _): give --camera-name",
                image_topics[i]
            )));
        }
        if let Some(j) = names[..i].iter().position(|m| m == n) {
            return Err(Error::Config(format!(
                "two cameras are named '{n}' ({} and {}): give each its own --camera-name",
                image_topics[j], image_topics[i]
            )));
        }
    }
    Ok(names)
}

/// Items paired in order with the cameras: none (each camera's default), one per camera,
/// or one for a single camera. `flag` names them in the error.
pub fn paired<T: Clone>(items: &[T], cameras: usize, flag: &str) -> Result<Vec<Option<T>>> {
    match items.len() {
        0 => Ok(vec![None; cameras]),
        n if n == cameras => Ok(items.iter().cloned().map(Some).collect()),
        n => Err(Error::Config(format!(
            "{n} {flag} for {cameras} cameras (--image-topic): give one per camera, in the same order"
        ))),
    }
}

/// An output topic of camera `name`: `<base>/<leaf>` with one camera (the names stay as
/// they were), `<base>/<name>/<leaf>` with several.
pub fn camera_topic(base: &str, leaf: &str, name: &str, several: bool) -> String {
    let base = base.trim_end_matches('/');
    match several {
        false => format!("{base}/{leaf}"),
        true => format!("{base}/{name}/{leaf}"),
    }
}

/// The cameras' turns: smooth weighted round-robin (nginx's) over the cameras that have a
/// frame waiting. Each turn every waiting camera gains its weight, the one ahead is
/// served and pays back the waiting cameras' total; over any run of turns where all wait,
/// camera i is served weight_i / sum of weights of them, each within one turn. A tie goes
/// to the camera served longest ago (a camera served alone while the others had nothing
/// does not also win the next tie).
#[derive(Clone, Debug)]
pub struct Turns {
    weights: Vec<u32>,
    credit: Vec<i64>,
    /// The turn each camera was last served in (0: never).
    served: Vec<u64>,
    turn: u64,
}

impl Turns {
    /// `weights`: one per camera, each at least 1 (`--camera-weight`).
    pub fn new(weights: Vec<u32>) -> Turns {
        let weights: Vec<u32> = weights.into_iter().map(|w| w.max(1)).collect();
        Turns {
            credit: vec![0; weights.len()],
            served: vec![0; weights.len()],
            turn: 0,
            weights,
        }
    }

    /// The camera to serve next among those `waiting` (indices); None when none waits.
    pub fn next(&mut self, waiting: impl Fn(usize) -> bool) -> Option<usize> {
        let mut total = 0i64;
        let mut best: Option<usize> = None;
        for i in 0..self.weights.len() {
            if !waiting(i) {
                continue;
            }
            self.credit[i] += self.weights[i] as i64;
            total += self.weights[i] as i64;
            let ahead = |b: usize| {
                (self.credit[i], std::cmp::Reverse(self.served[i]))
                    > (self.credit[b], std::cmp::Reverse(self.served[b]))
            };
            if best.is_none_or(ahead) {
                best = Some(i);
            }
        }
        let b = best?;
        self.credit[b] -= total;
        self.turn += 1;
        self.served[b] = self.turn;
        Some(b)
    }
}

/// The weights `--camera-weight` gives (none: all 1).
pub fn weights(given: &[u32], cameras: usize) -> Result<Vec<u32>> {
    if given.contains(&0) {
        return Err(Error::Config(
            "--camera-weight must be at least 1 (a camera of weight 0 would never be served: leave it out instead)".into(),
        ));
    }
    Ok(paired(given, cameras, "--camera-weight")?
        .into_iter()
        .map(|w| w.unwrap_or(1))
        .collect())
}

/// Between the cameras' sources and the one engine: a slot per camera holding its newest
/// frame (a newer one replaces it, counted as dropped for that camera), taken in `Turns`.
pub struct CameraQueue<T> {
    state: Mutex<QueueState<T>>,
    wake: Condvar,
}

struct QueueState<T> {
    slots: Vec<Option<T>>,
    turns: Turns,
    dropped: Vec<usize>,
    closed: bool,
    stopped: bool,
}

impl<T> CameraQueue<T> {
    pub fn new(weights: Vec<u32>) -> CameraQueue<T> {
        let n = weights.len();
        CameraQueue {
            state: Mutex::new(QueueState {
                slots: (0..n).map(|_| None).collect(),
                turns: Turns::new(weights),
                dropped: vec![0; n],
                closed: false,
                stopped: false,
            }),
            wake: Condvar::new(),
        }
    }

    /// Camera `camera`'s newest frame; false once the worker has stopped.
    pub fn offer(&self, camera: usize, item: T) -> bool {
        let mut g = hold(&self.state);
        if g.stopped {
            return false;
        }
        if g.slots[camera].replace(item).is_some() {
            g.dropped[camera] += 1;
        }
        self.wake.notify_one();
        true
    }

    /// The next camera's frame in turn; None once closed and empty, once stopped, or after
    /// `timeout` with nothing (when given).
    pub fn take(&self, timeout: Option<Duration>) -> Option<(usize, T)> {
        let mut g = hold(&self.state);
        let deadline = timeout.map(|t| std::time::Instant::now() + t);
        loop {
            if g.stopped {
                return None;
            }
            let s = &mut *g;
            if let Some(i) = s.turns.next(|i| s.slots[i].is_some()) {
                return s.slots[i].take().map(|t| (i, t));
            }
            if g.closed {
                return None;
            }
            g = wait_until(&self.wake, g, deadline)?;
        }
    }

    /// The frames due together, for one engine call: with `batch`, every camera whose turn
    /// comes before any camera's second turn (its newest frame), in turn order; without,
    /// the next camera's frame alone (`take`). A batch keeps the weights: with weights 2:1
    /// and both cameras always waiting the calls are [a], [a, b], [a], [a, b], ..., so the
    /// first is still served twice as often. None as for `take`.
    pub fn take_due(&self, timeout: Option<Duration>, batch: bool) -> Option<Vec<(usize, T)>> {
        let first = self.take(timeout)?;
        let mut due = vec![first];
        if !batch {
            return Some(due);
        }
        let mut g = hold(&self.state);
        loop {
            let s = &mut *g;
            // the turns as they would go on, a camera already due counting as waiting: the
            // batch ends where one of them would be served again (or none waits)
            let mut ahead = s.turns.clone();
            let is_due = |i: usize| due.iter().any(|(c, _)| *c == i);
            match ahead.next(|i| s.slots[i].is_some() || is_due(i)) {
                Some(i) if !is_due(i) => {
                    s.turns = ahead;
                    let item = s.slots[i].take().expect("waiting");
                    due.push((i, item));
                }
                _ => return Some(due),
            }
        }
    }

    /// The sources are done; the worker drains what waits, then `take` returns None.
    pub fn close(&self) {
        hold(&self.state).closed = true;
        self.wake.notify_all();
    }

    /// The worker is done (or failed); later offers are refused.
    pub fn stop(&self) {
        hold(&self.state).stopped = true;
        self.wake.notify_all();
    }

    /// Frames dropped per camera (replaced by a newer one of the same camera).
    pub fn dropped(&self) -> Vec<usize> {
        hold(&self.state).dropped.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fake engine on a fake clock: every camera offers a frame each tick, the engine
    /// takes one frame every `serve_every` ticks. Returns the frames served per camera.
    fn simulate(weights: Vec<u32>, ticks: usize, serve_every: usize) -> Vec<usize> {
        let n = weights.len();
        let q = CameraQueue::new(weights);
        let mut served = vec![0; n];
        for tick in 0..ticks {
            for c in 0..n {
                assert!(q.offer(c, tick));
            }
            if tick % serve_every == 0 {
                let (c, t) = q.take(Some(Duration::ZERO)).expect("a frame waits");
                assert_eq!(t, tick, "the camera's newest frame is served");
                served[c] += 1;
            }
        }
        served
    }

    #[test]
    fn two_cameras_at_twice_the_engines_rate_get_equal_shares() {
        // each camera offers a frame every tick, the engine serves one every 2 ticks: each
        // camera at twice the engine's rate. A queue of one shared by both (the second
        // camera's frame, offered after the first's, always replaces it) would serve the
        // second only.
        let served = simulate(vec![1, 1], 1000, 2);
        let (a, b) = (served[0] as f64, served[1] as f64);
        assert_eq!(served.iter().sum::<usize>(), 500);
        assert!((a - b).abs() <= 0.2 * (a + b) / 2.0, "shares {served:?}");
        // exact round-robin: within one frame
        assert!(served[0].abs_diff(served[1]) <= 1, "{served:?}");
    }

    #[test]
    fn camera_weights_share_the_engine_in_proportion() {
        let served = simulate(vec![3, 1], 800, 2);
        assert_eq!(served, vec![300, 100]);
        let served = simulate(vec![1, 2, 1], 400, 1);
        assert_eq!(served, vec![100, 200, 100]);
    }

    /// `simulate` with the engine taking the frames due together (`take_due`, batched):
    /// the frames served per camera, and the calls' sizes.
    fn simulate_batched(
        weights: Vec<u32>,
        ticks: usize,
        serve_every: usize,
    ) -> (Vec<usize>, Vec<usize>) {
        let n = weights.len();
        let q = CameraQueue::new(weights);
        let (mut served, mut sizes) = (vec![0; n], vec![]);
        for tick in 0..ticks {
            for c in 0..n {
                assert!(q.offer(c, tick));
            }
            if tick % serve_every == 0 {
                let due = q
                    .take_due(Some(Duration::ZERO), true)
                    .expect("a frame waits");
                let mut cams: Vec<usize> = due.iter().map(|(c, _)| *c).collect();
                cams.sort();
                cams.dedup();
                assert_eq!(
                    cams.len(),
                    due.len(),
                    "a camera twice in one call: {cams:?}"
                );
                for (c, t) in due {
                    assert_eq!(t, tick, "the camera's newest frame is served");
                    served[c] += 1;
                }
                sizes.push(cams.len());
            }
        }
        (served, sizes)
    }

    #[test]
    fn frames_due_together_are_every_cameras_newest_in_proportion_to_the_weights() {
        // equal weights: every call holds both cameras' newest frames
        let (served, sizes) = simulate_batched(vec![1, 1], 1000, 2);
        assert_eq!(served, vec![500, 500]);
        assert!(sizes.iter().all(|&n| n == 2), "{sizes:?}");
        // weights 2:1: a call holds the first camera every time, the second every other
        // time ([a, b], [a], ...), so the shares stay 2:1
        let (served, sizes) = simulate_batched(vec![2, 1], 600, 1);
        assert_eq!(served, vec![600, 300]);
        assert_eq!(sizes.iter().sum::<usize>(), 900);
        let (served, _) = simulate_batched(vec![1, 2, 1], 400, 1);
        assert_eq!(served, vec![200, 400, 200]);
        // a camera with nothing waiting is not waited for, and without `batch` one at a time
        let q = CameraQueue::new(vec![1, 1]);
        q.offer(1, 5);
        assert_eq!(q.take_due(Some(Duration::ZERO), true), Some(vec![(1, 5)]));
        q.offer(0, 6);
        q.offer(1, 7);
        assert_eq!(
            q.take_due(Some(Duration::ZERO), false).map(|v| v.len()),
            Some(1)
        );
        assert_eq!(
            q.take_due(Some(Duration::ZERO), true).map(|v| v.len()),
            Some(1)
        );
        assert_eq!(q.take_due(Some(Duration::ZERO), true), None);
    }

    #[test]
    fn a_quiet_camera_does_not_hold_the_others_back() {
        let q = CameraQueue::new(vec![1, 1]);
        for t in 0..5 {
            q.offer(0, t);
            assert_eq!(q.take(Some(Duration::ZERO)), Some((0, t)));
        }
        q.offer(1, 9);
        q.offer(0, 7);
        q.offer(0, 8);
        let a = q.take(Some(Duration::ZERO)).unwrap();
        let b = q.take(Some(Duration::ZERO)).unwrap();
        let mut got = [a, b];
        got.sort();
        assert_eq!(got, [(0, 8), (1, 9)]);
        assert_eq!(q.dropped(), vec![1, 0]);
        q.close();
        assert_eq!(q.take(None), None);
    }

    #[test]
    fn names_default_to_the_topics_first_segment_and_must_be_unique() {
        assert_eq!(default_name("/front/color/image_raw"), "front");
        assert_eq!(default_name("/camera/color/image_raw"), "camera");
        assert_eq!(default_name("image"), "image");
        let t = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(
            camera_names(&t(&["/front/image", "/rear/image"]), &[]).unwrap(),
            t(&["front", "rear"])
        );
        let e = camera_names(&t(&["/cam/a/image", "/cam/b/image"]), &[]).unwrap_err();
        assert!(e.to_string().contains("two cameras are named 'cam'"), "{e}");
        let e = camera_names(&t(&["/a", "/b"]), &t(&["x"])).unwrap_err();
        assert!(e.to_string().contains("1 --camera-name for 2"), "{e}");
        let e = camera_names(&t(&["/a"]), &t(&["no-dash"])).unwrap_err();
        assert!(e.to_string().contains("not a ROS name token"), "{e}");
        assert_eq!(
            camera_topic("/stepp", "cost", "front", false),
            "/stepp/cost"
        );
        assert_eq!(
            camera_topic("/stepp", "cost", "front", true),
            "/stepp/front/cost"
        );
        assert!(weights(&[0, 1], 2).is_err());
        assert_eq!(weights(&[], 2).unwrap(), vec![1, 1]);
    }
}
