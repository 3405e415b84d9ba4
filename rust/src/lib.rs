//! Numeric core of ctabs. Every module here is free of pyo3; the binding lives in
//! `python.rs`, compiled only with the `python` feature.

pub mod error;
pub mod sparse;

#[cfg(feature = "python")]
mod python;

pub use error::{CoreError, CoreResult};
