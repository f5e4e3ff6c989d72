//! Object contours in camera images: the paper's label pipeline for users' own photos
//! ([`label`]); the CNN detector and its evaluation come next (issue 4).

pub mod label;

pub use label::{LabelOptions, LabelResult, Region, paper_label};
