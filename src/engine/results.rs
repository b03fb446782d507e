//! What one call asks of the engine (`Want`) and what it hands back per frame
//! (`Processed`): the cost image, and beside it the extras asked for.

/// A frame's cost image.
#[derive(Clone, Debug)]
pub struct CostFrame {
    pub width: usize,
    pub height: usize,
    /// (height, width) costs, row-major.
    pub cost: Vec<f32>,
    /// The model version the cost came from: 0 for the one the engine was built with,
    /// one more for each `set_model`.
    pub model: u64,
}

/// One frame's superpixels and their pooled features (the training set's raw material).
#[derive(Clone, Debug)]
pub struct SegmentFeatures {
    /// Side of the square SLIC/backbone input.
    pub size: usize,
    /// size x size labels 0..count-1.
    pub labels: Vec<u32>,
    pub count: usize,
    pub dim: usize,
    /// count x dim mean features (0 for absent segments).
    pub means: Vec<f32>,
    /// Feature-grid cells per segment; 0 = absent from the grid.
    pub cells: Vec<u32>,
}

/// Per-segment details, for `--segments-out`, the Python results and tests.
#[derive(Clone, Debug)]
pub struct SegmentDetails {
    /// Labels at the SLIC resolution (size x size).
    pub labels: Vec<u32>,
    pub count: usize,
    pub errors: Vec<f32>,
    /// Feature-grid cells per segment (0 = absent from the grid).
    pub cells: Vec<u32>,
}

/// Stage timings of one frame, in ms (wall clock around each GPU submission, each stage
/// submitted and waited for on its own). Frames of one call that went through the
/// backbone as one batch share each GPU stage's time equally, so the frames' times add up
/// to the call's.
#[derive(Clone, Debug, Default)]
pub struct StageTimes {
    pub preprocess: f64,
    pub backbone: f64,
    pub slic: f64,
    pub head: f64,
    pub readback: f64,
    /// Frames that went through the backbone together with this one, itself included
    /// (1: alone).
    pub batched: usize,
}

/// What a call asks for, for every frame it is given: the cost image, and extras.
///
/// `Want::COST` is the cost image alone; `Want::COST.with_segments()` adds the segments
/// (what `--segments-out` and the Python results show); `Want::FEATURES` is the
/// superpixels and their pooled features without the autoencoder or the cost (the
/// training set's extraction, the only request an engine built by `features_only` takes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Want {
    /// The cost image (the autoencoder runs).
    pub cost: bool,
    /// Segment labels, per-segment reconstruction errors and cell counts
    /// (`SegmentDetails`); the errors come from the autoencoder, so this needs `cost`.
    pub segments: bool,
    /// Segment labels and pooled mean features (`SegmentFeatures`): what training and
    /// online adaptation learn from.
    pub features: bool,
    /// Stage timings (`StageTimes`); each stage is then submitted on its own, so a timed
    /// frame is a little slower than an untimed one.
    pub times: bool,
}

impl Want {
    /// The cost image alone.
    pub const COST: Want = Want {
        cost: true,
        segments: false,
        features: false,
        times: false,
    };
    /// Superpixels and pooled features alone (no autoencoder, no cost).
    pub const FEATURES: Want = Want {
        cost: false,
        segments: false,
        features: true,
        times: false,
    };
    pub const fn with_segments(self) -> Want {
        Want {
            segments: true,
            ..self
        }
    }
    pub const fn with_features(self) -> Want {
        Want {
            features: true,
            ..self
        }
    }
    pub const fn with_times(self) -> Want {
        Want {
            times: true,
            ..self
        }
    }
}

impl Default for Want {
    fn default() -> Want {
        Want::COST
    }
}

/// One frame's results: what its call's `Want` asked for, None for the rest.
#[derive(Clone, Debug)]
pub struct Processed {
    pub cost: Option<CostFrame>,
    pub segments: Option<SegmentDetails>,
    pub features: Option<SegmentFeatures>,
    pub times: Option<StageTimes>,
}
