//! Integration tests: one binary, modules by concern.

mod bad_input;
mod common;
mod detection;
mod end_to_end;
