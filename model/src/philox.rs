//! Counter-based normals: the step's noise, generated where it is used.
//!
//! A training step needs millions of Gaussian draws (the noise of every
//! noised stream). Drawn on the host they cost tens of milliseconds a step
//! and a host-to-device copy; here each value is a pure function of
//! `(key, sample, index)` — Philox4x32-10 (Salmon et al., "Parallel random
//! numbers: as easy as 1, 2, 3", SC 2011) and Box–Muller in f32 — so the
//! CUDA kernel (`kernels/rng.cu`) writes them straight into device memory and
//! the CPU computes the same values.
//!
//! Layout. A stream of one step has a 64-bit key ([`stream_key`]: seed, stream
//! tag, step). Value `j` of global sample `s` comes from the Philox block with
//! counter `[j / 4 (low, high 32 bits), s (low, high)]`: words `2p, 2p + 1` of
//! the block (p = (j mod 4) / 2) are the uniforms `u1, u2` of one Box–Muller
//! pair, and `j` even takes its cosine branch, odd its sine. So a sample's
//! noise does not depend on which rank draws it or on the batch around it,
//! the uniform bits are identical on every device, and the normals differ
//! only by the rounding of `logf` / `sincosf` (a few ulps; the device check
//! measures it).

use candle_core::{DType, Device, Tensor};

use crate::error::Result;
use crate::rng::Rng;

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// Philox4x32 with 10 rounds.
pub fn philox4x32_10(mut ctr: [u32; 4], mut key: [u32; 2]) -> [u32; 4] {
    for r in 0..10 {
        if r > 0 {
            key = [key[0].wrapping_add(W0), key[1].wrapping_add(W1)];
        }
        let p0 = (M0 as u64) * (ctr[0] as u64);
        let p1 = (M1 as u64) * (ctr[2] as u64);
        ctr = [((p1 >> 32) as u32) ^ ctr[1] ^ key[0], p1 as u32, ((p0 >> 32) as u32) ^ ctr[3] ^ key[1], p0 as u32];
    }
    ctr
}

/// The key of one stream of one step: a 64-bit hash of `(seed, tag, step)`
/// (the same mixing as [`Rng::keyed`]), as Philox's two key words.
pub fn stream_key(seed: u64, tag: u64, step: u64) -> [u32; 2] {
    let k = Rng::keyed(seed, &[tag, step]).next_u64();
    [k as u32, (k >> 32) as u32]
}

/// A 32-bit word as a uniform in (0, 1]: `x · 2⁻³² + 2⁻³³`, exact in f32
/// apart from the rounding of `x` to 24 bits (round to nearest even on every
/// device), so never 0.
#[inline]
pub fn uniform(x: u32) -> f32 {
    const INV32: f32 = 1.0 / 4_294_967_296.0;
    (x as f32).mul_add(INV32, INV32 / 2.0)
}

/// The four normals of one Philox block (cosine, sine of pair 0, then of pair 1).
#[inline]
pub fn block_normals(x: [u32; 4]) -> [f32; 4] {
    let pair = |a: u32, b: u32| {
        let r = (-2.0 * uniform(a).ln()).sqrt();
        let (s, c) = (std::f32::consts::TAU * uniform(b)).sin_cos();
        (r * c, r * s)
    };
    let (n0, n1) = pair(x[0], x[1]);
    let (n2, n3) = pair(x[2], x[3]);
    [n0, n1, n2, n3]
}

/// The Philox block of value group `g` (values `4g .. 4g + 4`) of `sample`.
#[inline]
pub fn block(key: [u32; 2], sample: u64, g: u64) -> [u32; 4] {
    philox4x32_10([g as u32, (g >> 32) as u32, sample as u32, (sample >> 32) as u32], key)
}

/// What one draw covers: `samples` consecutive global samples from
/// `first_sample`, `per_sample` values each, under one stream key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Span {
    pub key: [u32; 2],
    pub first_sample: u64,
    pub samples: usize,
    pub per_sample: usize,
}

impl Span {
    pub fn len(&self) -> usize {
        self.samples * self.per_sample
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The normals on the host, sample-major.
    pub fn normals_host(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.len());
        for s in 0..self.samples as u64 {
            let sample = self.first_sample + s;
            let mut j = 0;
            let mut g = 0u64;
            while j < self.per_sample {
                let v = block_normals(block(self.key, sample, g));
                let take = (self.per_sample - j).min(4);
                out.extend_from_slice(&v[..take]);
                j += take;
                g += 1;
            }
        }
        out
    }

    /// The raw Philox words behind the normals, `4 · ceil(per_sample / 4)` a
    /// sample (the device check compares them with the kernel's).
    pub fn bits_host(&self) -> Vec<u32> {
        let groups = self.per_sample.div_ceil(4) as u64;
        (0..self.samples as u64)
            .flat_map(|s| (0..groups).flat_map(move |g| block(self.key, self.first_sample + s, g)))
            .collect()
    }

    /// The normals as an f32 tensor of `shape` (`len()` values) on `device`:
    /// generated there by the kernel on CUDA, on the host otherwise.
    pub fn normals(&self, shape: &[usize], device: &Device) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if n != self.len() {
            return Err(crate::error::ModelError::Shape {
                tensor: "philox normals".into(),
                expected: format!("{} values ({} samples × {})", self.len(), self.samples, self.per_sample),
                actual: format!("shape {shape:?} ({n} values)"),
            });
        }
        #[cfg(feature = "cuda")]
        if let Device::Cuda(d) = device {
            return Ok(crate::cuda::rng::normals(self, d)?.reshape(shape)?);
        }
        Ok(Tensor::from_vec(self.normals_host(), shape, device)?.to_dtype(DType::F32)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Random123's published known-answer vectors (its `kat_vectors`).
    #[test]
    fn known_answers() {
        assert_eq!(philox4x32_10([0; 4], [0; 2]), [0x6627_e8d5, 0xe169_c58d, 0xbc57_ac4c, 0x9b00_dbd8]);
        assert_eq!(philox4x32_10([u32::MAX; 4], [u32::MAX; 2]), [0x408f_276d, 0x41c8_3b0e, 0xa20b_c7c6, 0x6d54_51fd]);
        assert_eq!(
            philox4x32_10([0x243f_6a88, 0x85a3_08d3, 0x1319_8a2e, 0x0370_7344], [0xa409_3822, 0x299f_31d0]),
            [0xd16c_fe09, 0x94fd_cceb, 0x5001_e420, 0x2412_6ea1]
        );
    }

    #[test]
    fn uniforms_are_in_the_open_closed_unit_interval() {
        assert!(uniform(0) > 0.0 && uniform(0) < 1e-9);
        assert_eq!(uniform(u32::MAX), 1.0);
        assert!(block_normals([0, 0, 0, 0]).iter().all(|v| v.is_finite()));
    }

    /// A sample's values do not depend on the batch around it: a span
    /// split at any sample gives the same values, so ranks holding
    /// different parts of a global batch draw what one rank would.
    #[test]
    fn values_depend_on_the_sample_not_the_split() {
        let key = stream_key(7, 2, 13);
        let whole = Span { key, first_sample: 0, samples: 6, per_sample: 11 };
        let all = whole.normals_host();
        for cut in [1, 2, 3, 5] {
            let a = Span { samples: cut, ..whole }.normals_host();
            let b = Span { first_sample: cut as u64, samples: 6 - cut, ..whole }.normals_host();
            let joined: Vec<f32> = a.into_iter().chain(b).collect();
            assert_eq!(
                joined.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                all.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
            );
        }
        // and other keys, samples and steps differ
        assert_ne!(all[..11], Span { key: stream_key(7, 2, 14), ..whole }.normals_host()[..11]);
        assert_ne!(all[..11], Span { key: stream_key(7, 3, 13), ..whole }.normals_host()[..11]);
        assert_ne!(all[..11], all[11..22]);
    }

    /// Mean, variance and a Kolmogorov–Smirnov distance to Φ of 400 k normals.
    #[test]
    fn normals_are_standard_normal() {
        let span = Span { key: stream_key(3, 2, 0), first_sample: 0, samples: 4, per_sample: 100_000 };
        let mut xs: Vec<f64> = span.normals_host().into_iter().map(f64::from).collect();
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.005, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "variance {var}");
        xs.sort_by(f64::total_cmp);
        let d = xs
            .iter()
            .enumerate()
            .step_by(97)
            .map(|(i, &x)| {
                let f = phi(x);
                ((i as f64 + 1.0) / n - f).abs().max((i as f64 / n - f).abs())
            })
            .fold(0.0, f64::max);
        // the 1% critical value of the KS statistic is 1.63 / sqrt(n)
        assert!(d < 1.63 / n.sqrt(), "KS distance {d} (critical {})", 1.63 / n.sqrt());
    }

    /// Φ(x) by Simpson's rule on the density (error far below the KS bound).
    fn phi(x: f64) -> f64 {
        let dens = |t: f64| (-0.5 * t * t).exp() / (2.0 * std::f64::consts::PI).sqrt();
        let (a, b) = (0.0, x.abs());
        let n = 200;
        let h = (b - a) / n as f64;
        let mut s = dens(a) + dens(b);
        for i in 1..n {
            s += dens(a + i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 };
        }
        let half = s * h / 3.0;
        if x >= 0.0 {
            0.5 + half
        } else {
            0.5 - half
        }
    }

    #[test]
    fn tensor_shape_is_checked() {
        let span = Span { key: [1, 2], first_sample: 0, samples: 2, per_sample: 3 };
        let e = span.normals(&[2, 4], &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("6 values") && e.contains("[2, 4]"), "{e}");
        let t = span.normals(&[2, 3], &Device::Cpu).unwrap();
        assert_eq!(t.flatten_all().unwrap().to_vec1::<f32>().unwrap(), span.normals_host());
    }
}
