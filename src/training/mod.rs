//! From a recorded walk to a trained model: the training set, training, evaluation; and
//! training while the robot walks (`online`).

pub mod dataset;
pub mod eval;
pub mod extract;
pub mod online;
pub mod train;
