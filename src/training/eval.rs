//! Evaluation (the protocol behind the paper's Table 1): cost images against labelled
//! traversability masks, per threshold: pixel accuracy, IoU of the traversable class,
//! precision and recall; the best threshold by accuracy. The best threshold is chosen on the
//! test labels, which a robot cannot do, so results are also reported at fixed thresholds:
//! the paper's 0.35 and the checkpoint's calibrated one (see `CostSettings`).

#[derive(Clone, Debug, Default)]
pub struct Counts {
    /// predicted traversable & labelled traversable, etc.
    pub tp: u64,
    pub fp: u64,
    pub fn_: u64,
    pub tn: u64,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct ThresholdResult {
    pub threshold: f32,
    pub accuracy: f64,
    pub iou: f64,
    pub precision: f64,
    pub recall: f64,
}

pub struct Evaluation {
    pub thresholds: Vec<f32>,
    pub counts: Vec<Counts>,
    pub frames: usize,
}

impl Evaluation {
    /// Evaluate at `thresholds` (sorted, duplicates removed; add the fixed ones to the grid).
    pub fn new(mut thresholds: Vec<f32>) -> Evaluation {
        thresholds.sort_by(|a, b| a.total_cmp(b));
        thresholds.dedup_by(|a, b| (*a - *b).abs() < 1e-6);
        let counts = vec![Counts::default(); thresholds.len()];
        Evaluation {
            thresholds,
            counts,
            frames: 0,
        }
    }

    /// Add one frame: cost per pixel (lower = traversable) and its mask (true = traversable).
    pub fn add(&mut self, cost: &[f32], traversable: &[bool]) {
        for (t, c) in self.thresholds.iter().zip(self.counts.iter_mut()) {
            for (&v, &gt) in cost.iter().zip(traversable) {
                match (v < *t, gt) {
                    (true, true) => c.tp += 1,
                    (true, false) => c.fp += 1,
                    (false, true) => c.fn_ += 1,
                    (false, false) => c.tn += 1,
                }
            }
        }
        self.frames += 1;
    }

    pub fn results(&self) -> Vec<ThresholdResult> {
        let r = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        self.thresholds
            .iter()
            .zip(&self.counts)
            .map(|(&threshold, c)| ThresholdResult {
                threshold,
                accuracy: r(c.tp + c.tn, c.tp + c.tn + c.fp + c.fn_),
                iou: r(c.tp, c.tp + c.fp + c.fn_),
                precision: r(c.tp, c.tp + c.fp),
                recall: r(c.tp, c.tp + c.fn_),
            })
            .collect()
    }

    /// The result at `threshold`, which must be one of the evaluated ones.
    pub fn at(&self, threshold: f32) -> Option<ThresholdResult> {
        self.results()
            .into_iter()
            .find(|r| (r.threshold - threshold).abs() < 1e-6)
    }

    pub fn best(&self) -> Option<ThresholdResult> {
        self.results()
            .into_iter()
            .max_by(|a, b| a.accuracy.partial_cmp(&b.accuracy).unwrap())
    }

    /// Accuracy of always predicting the majority class.
    pub fn constant_accuracy(&self) -> f64 {
        let c = &self.counts[0];
        let pos = c.tp + c.fn_;
        let total = c.tp + c.fn_ + c.fp + c.tn;
        if total == 0 {
            0.0
        } else {
            pos.max(total - pos) as f64 / total as f64
        }
    }
}

/// "0:1:0.05" -> 0, 0.05, ..., 1.
pub fn parse_thresholds(s: &str) -> Result<Vec<f32>, String> {
    let v: Vec<f64> = s
        .split(':')
        .map(|x| {
            x.parse::<f64>()
                .map_err(|_| format!("--thresholds {s}: expected START:END:STEP"))
        })
        .collect::<Result<_, _>>()?;
    if v.len() != 3 || v[2] <= 0.0 || v[1] < v[0] {
        return Err(format!(
            "--thresholds {s}: expected START:END:STEP with STEP > 0"
        ));
    }
    let n = ((v[1] - v[0]) / v[2] + 1e-9).floor() as usize;
    Ok((0..=n).map(|i| (v[0] + i as f64 * v[2]) as f32).collect())
}
