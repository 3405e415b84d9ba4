//! Numeric core of ctabs. Every module here is free of pyo3; the binding lives in
//! `python.rs`, compiled only with the `python` feature.

pub mod affine;
pub mod error;
pub mod export;
pub mod grid;
pub mod interval;
pub mod kernel;
pub mod mdp;
pub mod mvn;
pub mod normal;
pub mod recursion;
#[doc(hidden)]
pub mod roofline;
pub mod rows;
pub mod sparse;
pub mod stencil;
pub mod structured;
pub mod truncation;
pub mod vi;

#[cfg(feature = "python")]
mod python;

pub use error::{CoreError, CoreResult};
