//! The FLOP/s rates MFU is reported against: the card's datasheet peak
//! (what other trainers divide by) and the dense matmul rate measured on
//! the device (the practical ceiling).

use std::time::Instant;

use candle_core::{DType, Device, Tensor};

/// Measured dense matmul rate of `device` (FLOP/s), the MFU denominator
/// when `metrics.peak_flops` is 0.
pub fn measure_peak_flops(device: &Device, dtype: DType) -> candle_core::Result<f64> {
    let n = if device.is_cpu() { 512 } else { 8192 };
    // random operands: zeros (and to a lesser degree constants) can run faster than real data
    let a = Tensor::randn(0f32, 1.0, (n, n), device)?.to_dtype(dtype)?;
    let _ = a.matmul(&a)?; // warm-up
    device.synchronize()?;
    let reps = if device.is_cpu() { 3 } else { 10 };
    let t0 = Instant::now();
    for _ in 0..reps {
        let _ = a.matmul(&a)?;
    }
    device.synchronize()?;
    Ok(2.0 * (n as f64).powi(3) * reps as f64 / t0.elapsed().as_secs_f64())
}

/// The device's name as the driver reports it ("NVIDIA H100 80GB HBM3"), or "cpu".
pub fn device_name(device: &Device) -> String {
    #[cfg(feature = "cuda")]
    if let Device::Cuda(d) = device {
        return d.cuda_stream().context().name().unwrap_or_else(|_| "cuda".into());
    }
    let _ = device;
    "cpu".into()
}

/// The card's datasheet dense peak for `dtype` (FLOP/s), for the cards
/// whose figure is known: the denominator other trainers report MFU
/// against. bf16 dense tensor-core rates: H100 SXM and H200 989.4 T,
/// H100 NVL 835.5 T, H100 PCIe 756.5 T, A100 312 T; f32 without tensor
/// cores: 66.9, 60.0, 51.2 and 19.5 T.
pub fn datasheet_peak_flops(device: &Device, dtype: DType) -> Option<f64> {
    datasheet_peak_for(&device_name(device), dtype)
}

/// [`datasheet_peak_flops`] by card name.
pub fn datasheet_peak_for(name: &str, dtype: DType) -> Option<f64> {
    let n = name.to_ascii_uppercase();
    let (bf16, f32) = if n.contains("H200") || (n.contains("H100") && (n.contains("HBM3") || n.contains("SXM"))) {
        (989.4e12, 66.9e12)
    } else if n.contains("H100") && n.contains("NVL") {
        (835.5e12, 60.0e12)
    } else if n.contains("H100") && n.contains("PCIE") {
        (756.5e12, 51.2e12)
    } else if n.contains("A100") {
        (312e12, 19.5e12)
    } else {
        return None;
    };
    match dtype {
        DType::BF16 | DType::F16 => Some(bf16),
        DType::F32 => Some(f32),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datasheet_peaks_by_card_name() {
        assert_eq!(datasheet_peak_for("NVIDIA H100 80GB HBM3", DType::BF16), Some(989.4e12));
        assert_eq!(datasheet_peak_for("NVIDIA H200", DType::BF16), Some(989.4e12));
        assert_eq!(datasheet_peak_for("NVIDIA H100 PCIe", DType::BF16), Some(756.5e12));
        assert_eq!(datasheet_peak_for("NVIDIA H100 NVL", DType::F32), Some(60.0e12));
        assert_eq!(datasheet_peak_for("NVIDIA GeForce RTX 4090", DType::BF16), None);
    }
}
