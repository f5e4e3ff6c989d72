//! Integration tests: one binary, modules by concern.

#![allow(clippy::needless_range_loop, clippy::type_complexity)]

mod bad_input;
mod bags;
mod checkerboard;
mod clouds;
mod common;
mod contours;
mod detection;
mod devices;
mod end_to_end;
mod hostile_causes;
mod hostile_logs;
mod hostile_memory;
mod hostile_numbers;
mod hostile_outputs;
mod hostile_sweep;
mod hostile_time;
mod images;
mod kobuki;
mod live;
mod logs;
mod map;
mod rig;
mod vboard_log;
