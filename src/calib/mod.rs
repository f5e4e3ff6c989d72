pub mod checkerboard;
pub mod extrinsic;
pub mod homography;
pub mod intrinsics;
pub mod lm;
pub mod pnp;
pub mod session;
pub mod vboard;
