//! Flow error metrics of the standard benchmarks, accumulated over pixels: end-point error (EPE), the
//! fractions under 1, 3 and 5 px (Sintel), KITTI's outliers (EPE > 3 px and > 5% of the ground-truth
//! magnitude; Fl-all is their percentage) and Middlebury's angular error (the angle between the
//! space-time vectors (u, v, 1) and (u_gt, v_gt, 1)).

use crate::error::{invalid, Result};
use crate::formats::FlowMap;

/// End-point error: the Euclidean distance between a flow vector and the ground truth.
pub fn endpoint_error(flow: [f32; 2], gt: [f32; 2]) -> f64 {
    f64::from(flow[0] - gt[0]).hypot(f64::from(flow[1] - gt[1]))
}

/// Middlebury angular error, in degrees.
pub fn angular_error_deg(flow: [f32; 2], gt: [f32; 2]) -> f64 {
    let [u, v] = flow.map(f64::from);
    let [gu, gv] = gt.map(f64::from);
    let cosine =
        (u * gu + v * gv + 1.0) / ((u * u + v * v + 1.0) * (gu * gu + gv * gv + 1.0)).sqrt();
    cosine.clamp(-1.0, 1.0).acos().to_degrees()
}

/// KITTI's outlier test (written without the division, so a zero ground truth is an outlier above 3 px).
pub fn is_kitti_outlier(epe: f64, gt: [f32; 2]) -> bool {
    epe > 3.0 && epe > 0.05 * f64::from(gt[0]).hypot(f64::from(gt[1]))
}

/// Sums over the valid pixels of one or more flows; means are taken when asked.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FlowErrors {
    pub pixels: u64,
    pub epe_sum: f64,
    pub angular_sum_deg: f64,
    pub kitti_outliers: u64,
    /// Pixels with EPE under 1, 3 and 5 px.
    pub under: [u64; 3],
}

impl FlowErrors {
    /// The errors of `flow` (interleaved (u, v), `gt`'s size) over `gt`'s valid pixels.
    pub fn measure(flow: &[f32], gt: &FlowMap) -> Result<FlowErrors> {
        let pixels = gt.width * gt.height;
        if gt.uv.len() != 2 * pixels || gt.valid.len() != pixels || flow.len() != gt.uv.len() {
            return Err(invalid(format!(
                "a {}x{} ground truth ({} values, {} flags) against a flow of {} values",
                gt.width,
                gt.height,
                gt.uv.len(),
                gt.valid.len(),
                flow.len()
            )));
        }
        let mut errors = FlowErrors::default();
        let pixels = flow.chunks_exact(2).zip(gt.uv.chunks_exact(2));
        for ((f, g), _) in pixels.zip(&gt.valid).filter(|(_, &valid)| valid) {
            let (f, g) = ([f[0], f[1]], [g[0], g[1]]);
            let epe = endpoint_error(f, g);
            errors.pixels += 1;
            errors.epe_sum += epe;
            errors.angular_sum_deg += angular_error_deg(f, g);
            errors.kitti_outliers += u64::from(is_kitti_outlier(epe, g));
            for (count, limit) in errors.under.iter_mut().zip([1.0, 3.0, 5.0]) {
                *count += u64::from(epe < limit);
            }
        }
        Ok(errors)
    }

    /// Pools another set of pixels into these sums.
    pub fn add(&mut self, other: &FlowErrors) {
        self.pixels += other.pixels;
        self.epe_sum += other.epe_sum;
        self.angular_sum_deg += other.angular_sum_deg;
        self.kitti_outliers += other.kitti_outliers;
        for (a, b) in self.under.iter_mut().zip(other.under) {
            *a += b;
        }
    }

    fn mean(&self, sum: f64) -> f64 {
        if self.pixels == 0 {
            f64::NAN
        } else {
            sum / self.pixels as f64
        }
    }

    /// Mean EPE (NaN without valid pixels, like every mean here).
    pub fn epe(&self) -> f64 {
        self.mean(self.epe_sum)
    }

    /// Mean angular error, degrees.
    pub fn angular_error_deg(&self) -> f64 {
        self.mean(self.angular_sum_deg)
    }

    /// Fl-all: percentage of KITTI outliers.
    pub fn fl_all_percent(&self) -> f64 {
        100.0 * self.mean(self.kitti_outliers as f64)
    }

    /// Percentages of pixels with EPE under 1, 3 and 5 px.
    pub fn under_percent(&self) -> [f64; 3] {
        self.under.map(|n| 100.0 * self.mean(n as f64))
    }
}
