//! Int8 weight packing: groups of 4 reduction values per channel (`vpdpbusd`'s operand order), and the
//! per-tap zero-point corrections that go with them.

use super::shape::{packed_len, ConvShape, NR};

/// Packs int8 weights in PyTorch order `[cout][cin][kh][kw]` into panels: for panel `p` (output
/// channels `p·NR..`), tap `t = ky·kw + kx`, input channel `i`, reduction index `k = t·cin + i`, channel `j`:
/// `panels[p·taps·cin·NR + (k/4)·4·NR + 4·j + k%4]`. Requires `cin % 4 == 0` (callers pad channels so
/// that a tap is whole groups). Zero beyond `cout`.
pub fn pack_int8_into(shape: &ConvShape, weight: &[i8], panels: &mut [i8]) {
    let ConvShape {
        cout, cin, kh, kw, ..
    } = *shape;
    assert_eq!(cin % 4, 0, "int8 panels need cin % 4 == 0, got {cin}");
    assert_eq!(
        weight.len(),
        cout * cin * kh * kw,
        "weight size does not match {shape:?}"
    );
    let panel_len = shape.taps() * cin * NR;
    let panels = &mut panels[..packed_len(shape)];
    panels.fill(0);
    for (o, filter) in weight.chunks_exact(cin * kh * kw).enumerate() {
        let (p, j) = (o / NR, o % NR);
        for (i, plane) in filter.chunks_exact(kh * kw).enumerate() {
            for (t, &v) in plane.iter().enumerate() {
                let k = t * cin + i;
                panels[p * panel_len + (k / 4) * 4 * NR + 4 * j + k % 4] = v;
            }
        }
    }
}

/// The zero-point correction of taps inside the image: `out[(p·taps + t)·NR + j] =
/// Σ_i input_zeros[i] · weight[o = p·NR + j][i][t]` (0 for `o ≥ cout`).
pub fn zero_sums_into(shape: &ConvShape, weight: &[i8], input_zeros: &[i32], out: &mut [i32]) {
    let ConvShape {
        cout, cin, kh, kw, ..
    } = *shape;
    let taps = shape.taps();
    assert_eq!(
        weight.len(),
        cout * cin * taps,
        "weight size does not match {shape:?}"
    );
    assert_eq!(
        input_zeros.len(),
        cin,
        "one input zero point per input channel"
    );
    let out = &mut out[..cout.div_ceil(NR) * taps * NR];
    out.fill(0);
    for (o, filter) in weight.chunks_exact(cin * kh * kw).enumerate() {
        let (p, j) = (o / NR, o % NR);
        for (plane, &z) in filter.chunks_exact(taps).zip(input_zeros) {
            for (t, &v) in plane.iter().enumerate() {
                let sum = &mut out[(p * taps + t) * NR + j];
                *sum = sum.wrapping_add(z.wrapping_mul(v as i32));
            }
        }
    }
}
