//! One error type for the library; each variant maps to one C status code.

use std::fmt;

/// New variants may be added in later versions (hence `non_exhaustive`): match with a `_` arm.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum Error {
    /// An argument is out of range or inconsistent (image sizes, strides, options).
    InvalidArgument(String),
    /// The request is well formed but this build or CPU cannot do it.
    Unsupported(String),
    /// The weight file is not a valid csflow model.
    ModelFormat(String),
    /// Reading or writing a file failed.
    Io(String),
    /// A frame is larger than the size the session was planned for.
    SizeExceedsPlan(String),
    /// Memory for the session could not be obtained.
    OutOfMemory(String),
    /// A bug: an invariant of the library did not hold.
    Internal(String),
    /// The run was stopped by its session's [`CancelHandle`](crate::CancelHandle) at an iteration
    /// boundary; the outputs are unspecified.
    Cancelled(String),
    /// An earlier run of this session panicked (a csflow bug); the session refuses further runs.
    SessionPoisoned(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn message(&self) -> &str {
        match self {
            Error::InvalidArgument(m)
            | Error::Unsupported(m)
            | Error::ModelFormat(m)
            | Error::Io(m)
            | Error::SizeExceedsPlan(m)
            | Error::OutOfMemory(m)
            | Error::Internal(m)
            | Error::Cancelled(m)
            | Error::SessionPoisoned(m) => m,
        }
    }

    fn kind(&self) -> &'static str {
        match self {
            Error::InvalidArgument(_) => "invalid argument",
            Error::Unsupported(_) => "unsupported",
            Error::ModelFormat(_) => "model format",
            Error::Io(_) => "i/o",
            Error::SizeExceedsPlan(_) => "size exceeds plan",
            Error::OutOfMemory(_) => "out of memory",
            Error::Internal(_) => "internal error",
            Error::Cancelled(_) => "cancelled",
            Error::SessionPoisoned(_) => "session poisoned",
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.kind(), self.message())
    }
}

impl std::error::Error for Error {}

pub(crate) fn invalid(msg: impl Into<String>) -> Error {
    Error::InvalidArgument(msg.into())
}

pub(crate) fn format_error(msg: impl Into<String>) -> Error {
    Error::ModelFormat(msg.into())
}
