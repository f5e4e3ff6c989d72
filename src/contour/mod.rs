//! Object contours in camera images: the paper's label pipeline for users' own photos
//! ([`label`]) and the CNN detector run by tract ([`detect`]).

pub mod detect;
pub mod eval;
pub mod label;

pub use detect::{ContourDetector, ContourError, DetectedObject, Detection};

pub use label::{LabelOptions, LabelResult, Region, paper_label};
