//! Integration tests: one binary, modules by concern.

mod common;
mod detection;
