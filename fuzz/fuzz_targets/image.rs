//! Any bytes as a PNG or JPEG frame, decoded as `csflow_image_data_load` does (with its size limits).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Ok((w, h)) = csflow::testing::decode_image(data) {
        assert!(w as usize <= csflow::limits::MAX_SIDE && h as usize <= csflow::limits::MAX_SIDE);
    }
});
