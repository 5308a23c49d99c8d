//! The device generator against the host's (part of `worker check-kernels`,
//! feature `cuda`): the same key gives the same Philox words on both, the
//! normals within a few ulps, and the device writes a step's worth of noise
//! in a fraction of the host's time.

use std::time::Instant;

use candle_core::Device;
use nf_model::philox::{stream_key, Span};

use crate::tools::kernels_check::{time_it, Row};

/// Distance in units in the last place between two finite f32 values.
fn ulps(a: f32, b: f32) -> u64 {
    let key = |x: f32| {
        let i = x.to_bits() as i32;
        if i < 0 {
            i32::MIN as i64 - i as i64
        } else {
            i as i64
        }
    };
    (key(a) - key(b)).unsigned_abs()
}

/// Appends the generator's rows.
pub fn run(dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    let Device::Cuda(cd) = dev else { candle_core::bail!("the generator check needs a CUDA device") };
    // wan5b 4 layers B = 4, one noised stream: 4 samples of 48·8·24·20 values, odd sizes too
    for (samples, per) in [(4usize, 48 * 8 * 24 * 20), (3, 1001), (1, 3)] {
        let span = Span { key: stream_key(7, 2, 11), first_sample: 5, samples, per_sample: per };
        let bits_host = span.bits_host();
        let t0 = Instant::now();
        let host = span.normals_host();
        let host_ms = t0.elapsed().as_secs_f64() * 1e3;
        let bits_dev = nf_model::cuda::rng::bits(&span, cd)?.to_vec1::<u32>()?;
        let mismatched =
            bits_host.iter().zip(&bits_dev).filter(|(a, b)| a != b).count() + bits_host.len().abs_diff(bits_dev.len());
        rows.push(Row {
            what: format!("philox words, CUDA vs host ({samples} × {per}): mismatched fraction"),
            err: mismatched as f64 / bits_host.len().max(1) as f64,
            tol: 0.0,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        let dev_ms = 1e3 * time_it(dev, || nf_model::cuda::rng::normals(&span, cd).map(|_| ()))?;
        let d = nf_model::cuda::rng::normals(&span, cd)?.to_vec1::<f32>()?;
        let worst = host.iter().zip(&d).map(|(a, b)| ulps(*a, *b)).max().unwrap_or(0);
        rows.push(Row {
            what: format!("philox normals, CUDA vs host ({samples} × {per}): largest distance in ulps"),
            err: worst as f64,
            tol: 8.0,
            fused_ms: dev_ms,
            composite_ms: host_ms,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::ulps;

    #[test]
    fn ulp_distance() {
        assert_eq!(ulps(1.0, 1.0), 0);
        assert_eq!(ulps(1.0, f32::from_bits(1.0f32.to_bits() + 3)), 3);
        assert_eq!(ulps(-0.0, 0.0), 0);
        assert_eq!(ulps(f32::from_bits(1), -f32::from_bits(1)), 2);
    }
}
