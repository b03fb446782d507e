//! From a recorded walk to a trained model: the training set, training, evaluation.

pub mod dataset;
pub mod eval;
pub mod train;
