//! Structure-aware: the bundled model with values of its int8 section overwritten by the fuzzer's
//! bytes (scales, zero points, codes, biases: any bit patterns, extremes included). Loading either
//! fails naming a tensor or gives a model whose int8 profile then runs one small frame; never a panic.
#![no_main]

use safetensors::tensor::TensorView;
use safetensors::SafeTensors;
use std::sync::OnceLock;

type Tensor = (String, safetensors::Dtype, Vec<usize>, Vec<u8>);

fn bundled() -> &'static (
    Vec<Tensor>,
    Option<std::collections::HashMap<String, String>>,
) {
    static PARTS: OnceLock<(
        Vec<Tensor>,
        Option<std::collections::HashMap<String, String>>,
    )> = OnceLock::new();
    PARTS.get_or_init(|| {
        let bytes = csflow::bundled_model_bytes().expect("a build with the bundled model");
        let file = SafeTensors::deserialize(bytes).unwrap();
        let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
        let mut tensors: Vec<Tensor> = file
            .tensors()
            .into_iter()
            .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
            .collect();
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        (tensors, header.metadata().clone())
    })
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let (tensors, metadata) = bundled();
    let int8: Vec<usize> = (0..tensors.len())
        .filter(|&i| tensors[i].0.starts_with("int8."))
        .collect();
    let mut edited = tensors.clone();
    // Each 8-byte record: which int8 tensor (2 bytes), which byte offset (2 bytes), 4 bytes to write.
    for record in data.chunks_exact(8) {
        let t = &mut edited[int8[u16::from_le_bytes([record[0], record[1]]) as usize % int8.len()]];
        if t.3.len() >= 4 {
            let at = u16::from_le_bytes([record[2], record[3]]) as usize % (t.3.len() - 3);
            t.3[at..at + 4].copy_from_slice(&record[4..8]);
        }
    }
    let views: Vec<(String, TensorView)> = edited
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    let bytes = safetensors::serialize(views, metadata).unwrap();
    if let Ok(model) = csflow::Model::from_bytes_for(&bytes, &[csflow::Precision::Int8]) {
        let (w, h) = (128, 128);
        let options = csflow::SessionOptions {
            max_width: w,
            max_height: h,
            threads: 1,
            iters: 1,
            precision: csflow::Precision::Int8,
            ..Default::default()
        };
        let frame: Vec<u8> = (0..w * h).map(|i| (i * 7 % 251) as u8).collect();
        let image = csflow::Image::packed(&frame, w, h, csflow::PixelFormat::Gray8).unwrap();
        let mut flow = vec![0f32; w * h * 2];
        let mut session = csflow::Session::new(&model, options).unwrap();
        session
            .run(&image, &image, &mut csflow::FlowOutput::dense(&mut flow, w))
            .unwrap();
    }
});
