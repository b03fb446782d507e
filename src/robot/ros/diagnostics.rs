//! `/diagnostics` once a second (`diagnostic_msgs/DiagnosticArray`), the way
//! diagnostic_updater publishes a node's status for diagnostic_aggregator and
//! rqt_robot_monitor: one status named `<node>: traversability`, hardware id `stepp`,
//! its values the input rate per topic, the processed rate, drops, DDS losses, skips and
//! failures by reason, latency p50/p95 over the second and the adaptation's state. Its
//! level: WARN when no camera frame arrived in the second or frames were dropped or lost,
//! ERROR when frames came and every one failed.

use std::time::Instant;

use crate::data::messages::{DiagnosticArray, DiagnosticStatus, Header};
use crate::robot::adapt::AdaptStatus;
use crate::robot::pipeline::{Reasons, percentile};

pub const DIAGNOSTICS_TOPIC: &str = "/diagnostics";

/// The node's counters at one moment (cumulative since the start).
#[derive(Clone, Debug, Default)]
pub struct Snapshot {
    /// Messages taken per input topic.
    pub inputs: Vec<(String, usize)>,
    pub images_in: usize,
    pub published: usize,
    pub dropped: usize,
    /// Frames handed to the engine in one call with another camera's.
    pub due_together: usize,
    pub lost_in_dds: usize,
    pub skipped: Reasons,
    pub failed: Reasons,
    /// The newest latencies (image arrival to published), ms, oldest first.
    pub latencies_ms: Vec<f64>,
    pub adapt: Option<AdaptStatus>,
    /// Whether adaptation is learning (the `adapt` parameter).
    pub adapt_on: bool,
    /// Per camera, with several cameras (empty with one).
    pub cameras: Vec<CameraCounts>,
}

/// One camera's counters in a node serving several.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CameraCounts {
    pub name: String,
    pub images_in: usize,
    pub published: usize,
    /// Frames replaced by a newer one of the same camera before the engine took them.
    pub dropped: usize,
}

/// The status of the second between two snapshots.
pub struct Diagnostics {
    pub name: String,
    /// The previous status's time and counters (the start's, at first).
    last: (Instant, Snapshot),
}

fn level_name(level: u8) -> &'static str {
    ["OK", "WARN", "ERROR", "STALE"][level.min(3) as usize]
}

impl Diagnostics {
    /// For the node `node` (its bare name, as diagnostic_updater names statuses).
    pub fn new(node: &str) -> Diagnostics {
        Diagnostics {
            name: format!("{node}: traversability"),
            last: (Instant::now(), Snapshot::default()),
        }
    }

    /// The status since the previous call (since the start, the first time).
    pub fn status(&mut self, now: Instant, s: Snapshot) -> DiagnosticStatus {
        let (t0, prev) = std::mem::replace(&mut self.last, (now, Snapshot::default()));
        let dt = now.duration_since(t0).as_secs_f64().max(1e-3);
        let rate = |a: usize, b: usize| a.saturating_sub(b) as f64 / dt;
        let mut values: Vec<(String, String)> = vec![];
        for (topic, n) in &s.inputs {
            let before = prev
                .inputs
                .iter()
                .find(|(t, _)| t == topic)
                .map_or(0, |(_, n)| *n);
            values.push((
                format!("input rate {topic} (Hz)"),
                format!("{:.1}", rate(*n, before)),
            ));
        }
        let images = s.images_in.saturating_sub(prev.images_in);
        let frames = s.published.saturating_sub(prev.published);
        let dropped = s.dropped.saturating_sub(prev.dropped);
        let lost = s.lost_in_dds.saturating_sub(prev.lost_in_dds);
        let failed = s.failed.total().saturating_sub(prev.failed.total());
        let recent = &s.latencies_ms[s.latencies_ms.len().saturating_sub(frames)..];
        let ms = |q| percentile(recent, q).map_or("-".into(), |v| format!("{v:.1}"));
        values.extend([
            (
                "processed rate (Hz)".to_string(),
                format!("{:.1}", rate(s.published, prev.published)),
            ),
            ("frames published".into(), s.published.to_string()),
            ("dropped (engine busy)".into(), s.dropped.to_string()),
            ("lost in DDS".into(), s.lost_in_dds.to_string()),
            ("skipped".into(), s.skipped.total().to_string()),
            ("failed".into(), s.failed.total().to_string()),
            ("latency p50 (ms)".into(), ms(0.5)),
            ("latency p95 (ms)".into(), ms(0.95)),
        ]);
        if !s.cameras.is_empty() {
            values.push((
                "frames due together (one engine call)".into(),
                s.due_together.to_string(),
            ));
        }
        for (kind, reasons) in [("skipped", &s.skipped), ("failed", &s.failed)] {
            for (reason, (n, _)) in &reasons.0 {
                values.push((format!("{kind}: {reason}"), n.to_string()));
            }
        }
        values.push((
            "adaptation".into(),
            match (&s.adapt, s.adapt_on) {
                (None, _) => "off".into(),
                (Some(a), on) => format!(
                    "{}: model {}, {} updates, {} rows, loss {}",
                    if on { "learning" } else { "paused" },
                    a.model_version,
                    a.updates,
                    a.rows,
                    a.loss.map_or("-".into(), |l| format!("{l:.4}"))
                ),
            },
        ));
        let (level, message) = if images > 0 && frames == 0 && failed > 0 {
            (2, format!("every frame failed ({failed} in {dt:.1} s)"))
        } else if images == 0 {
            (1, format!("no camera frames in the last {dt:.1} s"))
        } else if dropped + lost > 0 {
            (
                1,
                format!("{dropped} frames dropped (engine busy), {lost} lost in DDS in {dt:.1} s"),
            )
        } else {
            (
                0,
                format!("{:.1} frames/s", rate(s.published, prev.published)),
            )
        };
        self.last = (now, s);
        DiagnosticStatus {
            level,
            name: self.name.clone(),
            message,
            hardware_id: "stepp".into(),
            values,
        }
    }

    /// One status per camera since the previous call, `{node}: camera <name>`: WARN when
    /// its images stopped or none of them was served (starved), else OK.
    fn camera_statuses(&self, now: Instant, s: &Snapshot) -> Vec<DiagnosticStatus> {
        let (t0, prev) = (&self.last.0, &self.last.1);
        let dt = now.duration_since(*t0).as_secs_f64().max(1e-3);
        let node = self.name.trim_end_matches(": traversability");
        s.cameras
            .iter()
            .map(|c| {
                let before = prev.cameras.iter().find(|p| p.name == c.name);
                let d =
                    |f: fn(&CameraCounts) -> usize| f(c).saturating_sub(before.map_or(0, f)) as f64;
                let (images, published) = (d(|c| c.images_in), d(|c| c.published));
                let (level, message) = if images == 0.0 {
                    (1, format!("no camera frames in the last {dt:.1} s"))
                } else if published == 0.0 {
                    (1, format!("no frame served in the last {dt:.1} s"))
                } else {
                    (0, format!("{:.1} frames/s", published / dt))
                };
                DiagnosticStatus {
                    level,
                    name: format!("{node}: camera {}", c.name),
                    message,
                    hardware_id: "stepp".into(),
                    values: vec![
                        ("input rate (Hz)".into(), format!("{:.1}", images / dt)),
                        (
                            "processed rate (Hz)".into(),
                            format!("{:.1}", published / dt),
                        ),
                        ("frames published".into(), c.published.to_string()),
                        ("dropped (a newer frame came)".into(), c.dropped.to_string()),
                    ],
                }
            })
            .collect()
    }

    /// The array to publish, stamped `stamp_ns`: the node's status, then one per camera
    /// when it serves several.
    pub fn message(&mut self, now: Instant, stamp_ns: u64, s: Snapshot) -> (u8, Vec<u8>) {
        let cameras = self.camera_statuses(now, &s);
        let st = self.status(now, s);
        let level = st.level;
        let m = DiagnosticArray {
            header: Header {
                stamp_ns,
                frame_id: String::new(),
            },
            status: std::iter::once(st).chain(cameras).collect(),
        };
        (level, m.encode())
    }
}

/// "OK", "WARN", "ERROR".
pub fn level(l: u8) -> &'static str {
    level_name(l)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn the_level_follows_the_second() {
        let mut d = Diagnostics::new("front_stepp");
        let t = Instant::now();
        let mut s = Snapshot {
            inputs: vec![("/cam".into(), 10)],
            images_in: 10,
            published: 10,
            latencies_ms: (0..10).map(|i| i as f64).collect(),
            ..Default::default()
        };
        let st = d.status(t + Duration::from_secs(1), s.clone());
        assert_eq!(
            (st.level, st.name.as_str()),
            (0, "front_stepp: traversability")
        );
        let v = |st: &DiagnosticStatus, k: &str| {
            st.values.iter().find(|(a, _)| a == k).unwrap().1.clone()
        };
        assert_eq!(v(&st, "input rate /cam (Hz)"), "10.0");
        assert_eq!(v(&st, "latency p95 (ms)"), "9.0");
        // no frame in the next second: WARN
        let st = d.status(t + Duration::from_secs(2), s.clone());
        assert_eq!(st.level, 1, "{}", st.message);
        // frames came, every one failed: ERROR
        s.images_in += 5;
        s.failed.add("processing the frame failed", "boom".into());
        let st = d.status(t + Duration::from_secs(3), s.clone());
        assert_eq!(st.level, 2, "{}", st.message);
        assert_eq!(v(&st, "failed: processing the frame failed"), "1");
        // drops: WARN
        s.images_in += 5;
        s.published += 3;
        s.dropped += 2;
        let st = d.status(t + Duration::from_secs(4), s);
        assert_eq!(st.level, 1, "{}", st.message);
        assert!(st.message.contains("2 frames dropped"));
    }
}
