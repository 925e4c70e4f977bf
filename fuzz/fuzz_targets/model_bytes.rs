//! Any bytes as a model file: loading returns a model or an error, never panics or hangs.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = csflow::Model::from_bytes(data);
});
