//! Typed errors.  The binding crate maps each variant to its own Python exception.

use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum Error {
    /// An argument is out of range or inconsistent (camera, step, rectangle, ...).
    #[error("{0}")]
    InvalidArgument(String),
    /// Arrays or boxes whose shapes do not fit together.
    #[error("{0}")]
    Shape(String),
    /// A render was stopped through its cancel flag.
    #[error("render cancelled")]
    Cancelled,
    /// An image could not be encoded.
    #[error("encoding failed: {0}")]
    Encode(String),
}

pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn invalid<T>(msg: impl Into<String>) -> Result<T> {
    Err(Error::InvalidArgument(msg.into()))
}
