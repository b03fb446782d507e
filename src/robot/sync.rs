//! Pairing each camera image with the nearest depth image, in one streaming pass (as ROS's
//! `message_filters` do): images and depth frames are pushed as they arrive, from a bag or a
//! network, and an image is decided once no nearer depth frame can still come: a depth
//! stream arrives in stamp order, so once a depth stamp at or past the image's has been
//! seen, every later one is farther (or the input ended). An aligned depth frame with the
//! image's own stamp decides it at once: pairing adds no latency on a live robot.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::data::frames::Depth;
use crate::features::preprocess::RgbImage;

/// An image and the depth frame paired with it.
pub struct Paired {
    pub stamp_ns: u64,
    pub rgb: RgbImage,
    /// Shared: several images may pair with one depth frame, and none copies it.
    pub depth: Arc<Depth>,
}

pub struct Synchroniser {
    tolerance_ns: u64,
    rgb: BTreeMap<u64, RgbImage>,
    depth: BTreeMap<u64, Arc<Depth>>,
    /// The newest depth stamp seen.
    watermark: Option<u64>,
    /// Images with no depth frame within the tolerance.
    pub unmatched: usize,
}

impl Synchroniser {
    pub fn new(tolerance_ns: u64) -> Synchroniser {
        Synchroniser {
            tolerance_ns,
            rgb: BTreeMap::new(),
            depth: BTreeMap::new(),
            watermark: None,
            unmatched: 0,
        }
    }

    pub fn push_rgb(&mut self, stamp_ns: u64, rgb: RgbImage) {
        self.rgb.insert(stamp_ns, rgb);
    }

    pub fn push_depth(&mut self, stamp_ns: u64, depth: Depth) {
        self.watermark = Some(self.watermark.map_or(stamp_ns, |w| w.max(stamp_ns)));
        self.depth.insert(stamp_ns, Arc::new(depth));
    }

    /// Whether the image with this stamp still waits to be decided.
    pub fn holds(&self, stamp_ns: u64) -> bool {
        self.rgb.contains_key(&stamp_ns)
    }

    /// Whether a depth frame with this stamp could still be paired with an image.
    pub fn wants_depth(&self, stamp_ns: u64) -> bool {
        match self.rgb.keys().next() {
            // images not yet seen may still come: keep what is recent
            None => true,
            Some(&oldest) => stamp_ns + self.tolerance_ns >= oldest,
        }
    }

    /// The images decided so far, in stamp order.
    pub fn ready(&mut self) -> Vec<Paired> {
        let Some(w) = self.watermark else {
            return vec![];
        };
        let decided: Vec<u64> = self.rgb.keys().copied().take_while(|&t| t <= w).collect();
        let out = decided.into_iter().filter_map(|t| self.decide(t)).collect();
        self.forget_old_depth();
        out
    }

    /// Decide the oldest images until at most `keep` wait: a live depth stream that
    /// stalls must not hold images (and their memory) forever.
    pub fn expire(&mut self, keep: usize) -> Vec<Paired> {
        let over = self.rgb.len().saturating_sub(keep);
        let oldest: Vec<u64> = self.rgb.keys().copied().take(over).collect();
        oldest.into_iter().filter_map(|t| self.decide(t)).collect()
    }

    /// The input ended: decide every image left.
    pub fn finish(&mut self) -> Vec<Paired> {
        let left: Vec<u64> = self.rgb.keys().copied().collect();
        left.into_iter().filter_map(|t| self.decide(t)).collect()
    }

    fn decide(&mut self, t: u64) -> Option<Paired> {
        let rgb = self.rgb.remove(&t)?;
        let tol = self.tolerance_ns;
        let nearest = self
            .depth
            .range(t.saturating_sub(tol)..=t.saturating_add(tol))
            .min_by_key(|(d, _)| d.abs_diff(t))
            .map(|(d, _)| *d);
        match nearest {
            Some(d) => Some(Paired {
                stamp_ns: t,
                rgb,
                depth: Arc::clone(&self.depth[&d]),
            }),
            None => {
                self.unmatched += 1;
                None
            }
        }
    }

    /// Depth frames older than any image still to come could use.
    fn forget_old_depth(&mut self) {
        let horizon = match (self.rgb.keys().next(), self.watermark) {
            (Some(&oldest), _) => oldest.saturating_sub(self.tolerance_ns),
            (None, Some(w)) => w.saturating_sub(2 * self.tolerance_ns),
            (None, None) => return,
        };
        self.depth = self.depth.split_off(&horizon);
    }
}
