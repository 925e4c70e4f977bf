//! The bounds that keep every call's work and memory finite, whatever the input. Each is checked where
//! the value enters the library (session options, model files); a value past its bound is an error
//! naming it (`InvalidArgument` for options, `ModelFormat` for model files), never a clamp.

/// Most refinement iterations a run may do: the paper evaluates with 24 (KITTI) and 32 (Sintel).
/// Applies to `SessionOptions::iters` and to a model file's `default_iters`.
pub const MAX_ITERS: usize = 100;

/// Most worker threads a session may start. More threads than cores only slows a frame down.
pub const MAX_THREADS: usize = 256;

/// Largest `max_width` and `max_height` of a session. Below it no size computed while planning can
/// overflow a 64-bit `usize`; the arena it asks for may still be more than the machine has (then
/// creation fails with `OutOfMemory`). See the README for how the arena grows with the frame size.
pub const MAX_SIDE: usize = 16384;

/// Largest model file or buffer accepted (the bundled one is 17 MB, an official f32 checkpoint
/// converted with its int8 section about 30 MB). A file is checked against it before it is read.
pub const MAX_MODEL_BYTES: usize = 256 << 20;

/// Largest JSON header of a model file (the safetensors header of a csflow model is about 40 KB).
pub const MAX_HEADER_BYTES: usize = 1 << 20;
