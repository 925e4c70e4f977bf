//! The C ABI (see include/csflow.h).
