pub mod extrinsic;
pub mod homography;
pub mod lm;
pub mod session;
pub mod vboard;
