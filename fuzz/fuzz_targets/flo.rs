//! Any bytes as a Middlebury `.flo` file: decoded or refused, never a panic or a huge allocation.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Ok((w, h, flow)) = csflow::flo::decode(data) {
        assert_eq!(flow.len(), 2 * w * h);
    }
});
