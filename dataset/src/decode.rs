//! Row validation and raw bytes → f32 conversion.
//!
//! [`check_row`] decides whether a row is usable, cheapest checks first, and
//! says what was expected vs found; a bad row gets a [`Skip`] and is skipped
//! (deterministically: it is a property of the data). The conversion helpers
//! turn little-endian f32 / f16 / bf16 bytes into f32, cropping `[C, F, H, W]`
//! latents to a window of frames on the way.

use std::mem::MaybeUninit;

use crate::error::{Skip, SkipReason};
use crate::rowgroup::RowRef;
use crate::schema::LatentDtype;

/// What to require of an optional stream (text or actions).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Want {
    /// Not read.
    Ignore,
    /// Checked for consistency (bytes vs shape, finite) when present.
    IfPresent,
    /// Required with these trailing dims: text `[L, D]`; actions `(A, action_dim)`.
    Exactly(usize, usize),
}

impl Want {
    pub fn reads(self) -> bool {
        self != Want::Ignore
    }
}

/// The checks a row must pass.
#[derive(Clone, Debug, PartialEq)]
pub struct RowRules {
    /// Required latent channels C (None = any).
    pub channels: Option<usize>,
    /// Required latent (H, W) (None = any).
    pub hw: Option<(usize, usize)>,
    /// Minimum latent frames F (the crop length).
    pub min_frames: usize,
    pub text: Want,
    pub actions: Want,
    /// Scan the latents for NaN/Inf here. The loader turns this off and
    /// checks while it copies the crop ([`extend_latent_crop_checked`]):
    /// one pass over the bytes instead of two.
    pub scan_latent: bool,
}

impl RowRules {
    /// Self-consistency only: any C, H, W, F; text and actions checked when present.
    pub fn any() -> Self {
        Self {
            channels: None,
            hw: None,
            min_frames: 1,
            text: Want::IfPresent,
            actions: Want::IfPresent,
            scan_latent: true,
        }
    }
}

/// The skip for a latent with a NaN/Inf at element `i` of `[C, F, H, W]`.
pub fn nonfinite_latent(i: usize, [_, f, h, w]: [usize; 4]) -> Skip {
    let (ci, rest) = (i / (f * h * w), i % (f * h * w));
    skip(
        SkipReason::NonFinite,
        format!("latent has NaN/Inf at element {i} (c={ci}, f={}, h={}, w={})", rest / (h * w), rest / w % h, rest % w),
    )
}

/// A usable row's metadata.
#[derive(Clone, Debug, PartialEq)]
pub struct RowInfo {
    pub clip_id: String,
    pub dtype: LatentDtype,
    /// `[C, F, H, W]`.
    pub shape: [usize; 4],
    /// `[L, D]` when a text embedding was read.
    pub text: Option<[usize; 2]>,
    /// `[F, A, action_dim]` when actions were read.
    pub actions: Option<[usize; 3]>,
    pub fps: f32,
}

fn skip(reason: SkipReason, detail: String) -> Skip {
    Skip::new(reason, detail)
}

fn dims<const N: usize>(s: &[i64]) -> Option<[usize; N]> {
    if s.len() != N || s.iter().any(|&d| d <= 0 || d > i32::MAX as i64) {
        return None;
    }
    let mut out = [0; N];
    for (o, &d) in out.iter_mut().zip(s) {
        *o = d as usize;
    }
    Some(out)
}

/// Checks one row against `rules`.
pub fn check_row(row: &RowRef<'_>, rules: &RowRules) -> Result<RowInfo, Skip> {
    use SkipReason::*;
    let clip_id = row.clip_id().ok_or_else(|| skip(DecodeError, "clip_id is null".into()))?.to_string();
    let dtype_s = row.dtype().ok_or_else(|| skip(DecodeError, "latent_dtype is null".into()))?;
    let dtype = LatentDtype::parse(dtype_s)
        .ok_or_else(|| skip(UnknownDtype, format!("latent_dtype \"{dtype_s}\"; expected f32, f16 or bf16")))?;
    let raw_shape = row.shape().ok_or_else(|| skip(DecodeError, "latent_shape is null".into()))?;
    let shape: [usize; 4] = dims(&raw_shape).ok_or_else(|| {
        skip(ShapeMismatch, format!("latent_shape {raw_shape:?}; expected 4 positive dims [C, F, H, W]"))
    })?;
    let latent = row.latent().ok_or_else(|| skip(DecodeError, "latent is null".into()))?;
    let need = shape.iter().product::<usize>() * dtype.size();
    if latent.len() != need {
        return Err(skip(
            ShapeMismatch,
            format!("latent has {} bytes; shape {shape:?} {} needs {need}", latent.len(), dtype.as_str()),
        ));
    }
    let [c, f, h, w] = shape;
    if let Some(want) = rules.channels {
        if c != want {
            return Err(skip(
                WrongChannels,
                format!("{c} latent channels (shape {shape:?}); the model expects {want}"),
            ));
        }
    }
    if let Some((wh, ww)) = rules.hw {
        if (h, w) != (wh, ww) {
            return Err(skip(ShapeMismatch, format!("latent H×W {h}×{w}; the dataset's clips are {wh}×{ww}")));
        }
    }
    if f < rules.min_frames {
        return Err(skip(TooShort, format!("{f} latent frames; the crop needs {}", rules.min_frames)));
    }
    let text = check_side(
        row.text(),
        rules.text,
        &Side {
            name: "text_emb",
            reason: TextMismatch,
            parse: |s: &[i64]| {
                let d: [usize; 2] = dims(s)?;
                Some((d, d[0] * d[1]))
            },
            matches: |d: &[usize; 2], (l, dd)| d == &[l, dd],
            describe: |(l, d)| format!("[{l}, {d}]"),
        },
    )?;
    let actions = check_side(
        row.actions(),
        rules.actions,
        &Side {
            name: "actions",
            reason: ActionMismatch,
            parse: |s: &[i64]| {
                let d: [usize; 3] = dims(s)?;
                (d[0] == f).then_some((d, d[0] * d[1] * d[2]))
            },
            matches: |d: &[usize; 3], (a, ad)| d[1] == a && d[2] == ad,
            describe: |(a, d)| format!("[{f}, {a}, {d}]"),
        },
    )?;
    if rules.scan_latent {
        if let Some(i) = first_nonfinite(latent, dtype) {
            return Err(nonfinite_latent(i, shape));
        }
    }
    Ok(RowInfo { clip_id, dtype, shape, text, actions, fps: row.fps() })
}

/// Checks an optional f32 stream (text or actions) against what is wanted.
/// What a side column (text embeddings, actions) is checked against: its
/// name and skip reason, `parse` (its shape → dims and value count),
/// `matches` (dims against the model's `(a, b)`), `describe` (the expected
/// shape, for the message).
struct Side<P, M, S> {
    name: &'static str,
    reason: SkipReason,
    parse: P,
    matches: M,
    describe: S,
}

fn check_side<D: std::fmt::Debug, P, M, S>(
    col: crate::rowgroup::SideCol<'_>,
    want: Want,
    side: &Side<P, M, S>,
) -> Result<Option<D>, Skip>
where
    P: Fn(&[i64]) -> Option<(D, usize)>,
    M: Fn(&D, (usize, usize)) -> bool,
    S: Fn((usize, usize)) -> String,
{
    let Side { name, reason, parse, matches, describe } = side;
    let (name, reason) = (*name, *reason);
    let required = match want {
        Want::Ignore => return Ok(None),
        Want::IfPresent => None,
        Want::Exactly(a, b) => Some((a, b)),
    };
    let expected = || required.map(describe).unwrap_or_else(|| "a shape matching its bytes".into());
    let (blob, shape) = match col {
        Some((Some(b), Some(s))) => (b, s),
        Some((None, None)) | None => {
            return match required {
                Some(_) => Err(skip(reason, format!("no {name}; the model expects {}", expected()))),
                None => Ok(None),
            }
        }
        Some((b, s)) => {
            return Err(skip(reason, format!("{name} is {} but its shape is {}", some(b.is_some()), some(s.is_some()))))
        }
    };
    let Some((d, n)) = parse(&shape) else {
        return Err(skip(reason, format!("{name}_shape {shape:?}; expected {}", expected())));
    };
    if let Some(r) = required {
        if !matches(&d, r) {
            return Err(skip(reason, format!("{name}_shape {shape:?}; expected {}", expected())));
        }
    }
    if blob.len() != n * 4 {
        return Err(skip(reason, format!("{name} has {} bytes; shape {shape:?} f32 needs {}", blob.len(), n * 4)));
    }
    if let Some(i) = first_nonfinite(blob, LatentDtype::F32) {
        return Err(skip(SkipReason::NonFinite, format!("{name} has NaN/Inf at element {i}")));
    }
    Ok(Some(d))
}

fn some(b: bool) -> &'static str {
    if b {
        "present"
    } else {
        "null"
    }
}

/// Exponent mask of `dtype`: all bits set = NaN or ±Inf.
fn exp_mask(dtype: LatentDtype) -> u32 {
    match dtype {
        LatentDtype::F32 => 0x7f80_0000,
        LatentDtype::F16 => 0x7c00,
        LatentDtype::Bf16 => 0x7f80,
    }
}

/// Whether any element is NaN/Inf (branch-free, vectorisable pass).
pub fn any_nonfinite(bytes: &[u8], dtype: LatentDtype) -> bool {
    let m = exp_mask(dtype);
    let bad = match dtype {
        LatentDtype::F32 => bytes
            .chunks_exact(4)
            .fold(0u32, |acc, b| acc | (u32::from_le_bytes(b.try_into().expect("4 bytes")) & m == m) as u32),
        _ => bytes
            .chunks_exact(2)
            .fold(0u32, |acc, b| acc | (u16::from_le_bytes(b.try_into().expect("2 bytes")) as u32 & m == m) as u32),
    };
    bad != 0
}

/// Index of the first NaN/Inf element, if any (the fast pass first, the position only on failure).
pub fn first_nonfinite(bytes: &[u8], dtype: LatentDtype) -> Option<usize> {
    if !any_nonfinite(bytes, dtype) {
        return None;
    }
    let m = exp_mask(dtype);
    match dtype {
        LatentDtype::F32 => bytes.chunks_exact(4).position(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) & m == m),
        _ => bytes.chunks_exact(2).position(|b| u16::from_le_bytes([b[0], b[1]]) as u32 & m == m),
    }
}

/// Elements copied per block before they are scanned, while still in L1.
const CHECK_BLOCK: usize = 4096;

/// Writes `bytes` (little-endian `dtype`) into `dst` (exactly as many
/// elements) as f32 and reports whether any was NaN/Inf — one pass over the
/// source: f32 is copied block by block and each block scanned while in cache.
pub fn write_f32_checked(dst: &mut [MaybeUninit<f32>], bytes: &[u8], dtype: LatentDtype) -> bool {
    let m = exp_mask(dtype);
    assert_eq!(dst.len() * dtype.size(), bytes.len(), "destination and source sizes differ");
    let mut bad = 0u32;
    if dtype == LatentDtype::F32 {
        for (d, s) in dst.chunks_mut(CHECK_BLOCK).zip(bytes.chunks(CHECK_BLOCK * 4)) {
            #[cfg(target_endian = "little")]
            // SAFETY: `d` has room for exactly s.len() / 4 f32 (asserted above);
            // any bit pattern is a valid f32, and on little-endian the bytes are the values.
            unsafe {
                std::ptr::copy_nonoverlapping(s.as_ptr(), d.as_mut_ptr() as *mut u8, s.len());
            }
            #[cfg(not(target_endian = "little"))]
            for (o, b) in d.iter_mut().zip(s.chunks_exact(4)) {
                o.write(f32::from_le_bytes(b.try_into().expect("4 bytes")));
            }
            // SAFETY: every element of `d` was written just above.
            let d: &[f32] = unsafe { &*(d as *const [MaybeUninit<f32>] as *const [f32]) };
            bad |= d.iter().fold(0u32, |acc, x| acc | (x.to_bits() & m == m) as u32);
        }
        return bad != 0;
    }
    #[cfg(target_endian = "little")]
    if dtype == LatentDtype::Bf16 {
        // Aligned source (the usual case): u16 loads, widen and shift, vectorised.
        if let Ok(src) = bytemuck::try_cast_slice::<u8, u16>(bytes) {
            for (o, &bits) in dst.iter_mut().zip(src) {
                bad |= (bits as u32 & m == m) as u32;
                o.write(f32::from_bits((bits as u32) << 16));
            }
            return bad != 0;
        }
    }
    for (o, b) in dst.iter_mut().zip(bytes.chunks_exact(2)) {
        let bits = u16::from_le_bytes(b.try_into().expect("2 bytes"));
        bad |= (bits as u32 & m == m) as u32;
        o.write(match dtype {
            LatentDtype::Bf16 => f32::from_bits((bits as u32) << 16),
            _ => half::f16::from_bits(bits).to_f32(),
        });
    }
    bad != 0
}

/// [`extend_f32`] that also reports whether any element was NaN/Inf.
pub fn extend_f32_checked(out: &mut Vec<f32>, bytes: &[u8], dtype: LatentDtype) -> bool {
    let n = bytes.len() / dtype.size();
    out.reserve(n);
    let bad = write_f32_checked(&mut out.spare_capacity_mut()[..n], bytes, dtype);
    // SAFETY: `write_f32_checked` wrote all n elements after the old length.
    unsafe { out.set_len(out.len() + n) };
    bad
}

/// Writes frames `offset..offset+frames` of `[C, F, H, W]` latents into `dst`
/// (exactly `C·frames·H·W` elements) as f32 `(C, frames, H, W)`, checking the
/// whole clip for NaN/Inf in the same pass (frames outside the crop are only
/// scanned). On a bad element returns its index in `[C, F, H, W]`; `dst` is
/// then partly written and must be treated as uninitialised.
pub fn fill_latent_crop_checked(
    dst: &mut [MaybeUninit<f32>],
    bytes: &[u8],
    dtype: LatentDtype,
    shape: [usize; 4],
    offset: usize,
    frames: usize,
) -> Result<(), usize> {
    let [c, f, h, w] = shape;
    let plane = h * w * dtype.size();
    let mut bad = false;
    for (ci, d) in (0..c).zip(dst.chunks_mut(frames * h * w)) {
        let ch = &bytes[ci * f * plane..(ci + 1) * f * plane];
        let (pre, rest) = ch.split_at(offset * plane);
        let (crop, post) = rest.split_at(frames * plane);
        bad |= any_nonfinite(pre, dtype) | any_nonfinite(post, dtype);
        bad |= write_f32_checked(d, crop, dtype);
    }
    if bad {
        return Err(first_nonfinite(bytes, dtype).unwrap_or(0));
    }
    Ok(())
}

/// [`fill_latent_crop_checked`] appending to a vector; on a bad element nothing is appended.
pub fn extend_latent_crop_checked(
    out: &mut Vec<f32>,
    bytes: &[u8],
    dtype: LatentDtype,
    shape: [usize; 4],
    offset: usize,
    frames: usize,
) -> Result<(), usize> {
    let n = shape[0] * frames * shape[2] * shape[3];
    out.reserve(n);
    fill_latent_crop_checked(&mut out.spare_capacity_mut()[..n], bytes, dtype, shape, offset, frames)?;
    // SAFETY: on success all n elements after the old length were written.
    unsafe { out.set_len(out.len() + n) };
    Ok(())
}

/// Appends `bytes` (little-endian `dtype`) to `out` as f32.
pub fn extend_f32(out: &mut Vec<f32>, bytes: &[u8], dtype: LatentDtype) {
    let n = bytes.len() / dtype.size();
    out.reserve(n);
    let spare = &mut out.spare_capacity_mut()[..n];
    match dtype {
        LatentDtype::F32 => {
            #[cfg(target_endian = "little")]
            // SAFETY: `spare` has room for n f32 (reserved above); f32 has no invalid
            // bit patterns and on a little-endian target the bytes are the values.
            unsafe {
                std::ptr::copy_nonoverlapping(bytes.as_ptr(), spare.as_mut_ptr() as *mut u8, n * 4);
            }
            #[cfg(not(target_endian = "little"))]
            for (o, b) in spare.iter_mut().zip(bytes.chunks_exact(4)) {
                o.write(f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
            }
        }
        LatentDtype::Bf16 => {
            for (o, b) in spare.iter_mut().zip(bytes.chunks_exact(2)) {
                o.write(f32::from_bits((u16::from_le_bytes(b.try_into().expect("2 bytes")) as u32) << 16));
            }
        }
        LatentDtype::F16 => {
            for (o, b) in spare.iter_mut().zip(bytes.chunks_exact(2)) {
                o.write(half::f16::from_bits(u16::from_le_bytes(b.try_into().expect("2 bytes"))).to_f32());
            }
        }
    }
    // SAFETY: the n elements after the old length were all written above.
    unsafe { out.set_len(out.len() + n) };
}

/// Appends frames `offset..offset+frames` of `[C, F, H, W]` latents as f32 `(C, frames, H, W)`.
pub fn extend_latent_crop(
    out: &mut Vec<f32>,
    bytes: &[u8],
    dtype: LatentDtype,
    shape: [usize; 4],
    offset: usize,
    frames: usize,
) {
    let [c, f, h, w] = shape;
    let (plane, es) = (h * w, dtype.size());
    for ci in 0..c {
        let start = (ci * f + offset) * plane * es;
        extend_f32(out, &bytes[start..start + frames * plane * es], dtype);
    }
}

/// All of `bytes` (f32 LE) as a vector.
pub fn f32_vec(bytes: &[u8]) -> Vec<f32> {
    let mut v = Vec::new();
    extend_f32(&mut v, bytes, LatentDtype::F32);
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_round_trip() {
        let xs = [1.5f32, -2.25, 0.0, 1e-3];
        let mut out = Vec::new();
        extend_f32(&mut out, &crate::writer::f32_bytes(&xs), LatentDtype::F32);
        assert_eq!(out, xs);
        let bf: Vec<u8> = xs.iter().flat_map(|x| half::bf16::from_f32(*x).to_bits().to_le_bytes()).collect();
        let f16: Vec<u8> = xs.iter().flat_map(|x| half::f16::from_f32(*x).to_bits().to_le_bytes()).collect();
        for (b, d) in [(bf, LatentDtype::Bf16), (f16, LatentDtype::F16)] {
            let mut out = Vec::new();
            extend_f32(&mut out, &b, d);
            for (a, e) in out.iter().zip(xs) {
                assert!((a - e).abs() < 1e-2, "{d:?}: {a} vs {e}");
            }
        }
    }

    #[test]
    fn crop_takes_the_frame_window_of_every_channel() {
        // [C=2, F=3, H=1, W=2]: value = 100c + 10f + w
        let shape = [2, 3, 1, 2];
        let xs: Vec<f32> =
            (0..2).flat_map(|c| (0..3).flat_map(move |f| (0..2).map(move |w| (100 * c + 10 * f + w) as f32))).collect();
        let mut out = Vec::new();
        extend_latent_crop(&mut out, &crate::writer::f32_bytes(&xs), LatentDtype::F32, shape, 1, 2);
        assert_eq!(out, [10., 11., 20., 21., 110., 111., 120., 121.]);
        let mut checked = vec![7.0];
        extend_latent_crop_checked(&mut checked, &crate::writer::f32_bytes(&xs), LatentDtype::F32, shape, 1, 2)
            .unwrap();
        assert_eq!(checked[1..], out);
        // A NaN outside the crop window still rejects the clip, and nothing is appended.
        let mut ys = xs.clone();
        ys[6] = f32::NAN; // c=1, f=0
        let mut checked = vec![7.0];
        let e = extend_latent_crop_checked(&mut checked, &crate::writer::f32_bytes(&ys), LatentDtype::F32, shape, 1, 2);
        assert_eq!((e, checked), (Err(6), vec![7.0]));
    }

    #[test]
    fn checked_half_conversions() {
        let xs = [1.5f32, -2.25, 0.0, 8.0, 3.0, -1.0];
        for dtype in [LatentDtype::Bf16, LatentDtype::F16] {
            let enc = crate::synth::encode(&xs, dtype);
            for (start, bytes) in [(0, &enc[..]), (2, &[&[0u8][..], &enc[..]].concat()[1..])] {
                let mut out = Vec::new();
                assert!(!extend_f32_checked(&mut out, bytes, dtype), "{dtype:?} offset {start}");
                assert_eq!(out, xs, "{dtype:?} (aligned and unaligned sources)");
            }
            let mut bad = xs.to_vec();
            bad[4] = f32::INFINITY;
            assert!(extend_f32_checked(&mut Vec::new(), &crate::synth::encode(&bad, dtype), dtype));
        }
    }

    #[test]
    fn nonfinite_positions() {
        let mut xs = vec![0f32; 100];
        assert_eq!(first_nonfinite(&crate::writer::f32_bytes(&xs), LatentDtype::F32), None);
        xs[37] = f32::NAN;
        xs[60] = f32::INFINITY;
        assert_eq!(first_nonfinite(&crate::writer::f32_bytes(&xs), LatentDtype::F32), Some(37));
        let bf: Vec<u8> = [0.0f32, 1.0, f32::NEG_INFINITY]
            .iter()
            .flat_map(|x| half::bf16::from_f32(*x).to_bits().to_le_bytes())
            .collect();
        assert_eq!(first_nonfinite(&bf, LatentDtype::Bf16), Some(2));
        let h: Vec<u8> =
            [1.0f32, f32::NAN].iter().flat_map(|x| half::f16::from_f32(*x).to_bits().to_le_bytes()).collect();
        assert_eq!(first_nonfinite(&h, LatentDtype::F16), Some(1));
    }
}

#[cfg(test)]
mod speed {
    use super::*;

    /// `cargo test --release -p nf-dataset --lib copy_speed -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn copy_speed() {
        let shape = [16, 16, 32, 32];
        let src: Vec<u8> = (0..16 * 16 * 32 * 32 * 4).map(|i| (i % 251) as u8 & 0x3f).collect();
        let samples = 16;
        let t = std::time::Instant::now();
        let mut fresh_total = 0;
        for _ in 0..20 {
            let mut out = Vec::with_capacity(samples * src.len() / 4);
            for _ in 0..samples {
                extend_latent_crop_checked(&mut out, &src, LatentDtype::F32, shape, 0, 16).unwrap();
            }
            fresh_total += out.len();
            std::hint::black_box(&out);
        }
        let fresh = t.elapsed().as_secs_f64();
        let mut out = Vec::with_capacity(samples * src.len() / 4);
        let t = std::time::Instant::now();
        for _ in 0..20 {
            out.clear();
            for _ in 0..samples {
                extend_latent_crop_checked(&mut out, &src, LatentDtype::F32, shape, 0, 16).unwrap();
            }
            std::hint::black_box(&out);
        }
        let reused = t.elapsed().as_secs_f64();
        let mut out2 = vec![0u8; samples * src.len()];
        let t = std::time::Instant::now();
        for _ in 0..20 {
            for s in 0..samples {
                out2[s * src.len()..(s + 1) * src.len()].copy_from_slice(&src);
            }
            std::hint::black_box(&out2);
        }
        let memcpy = t.elapsed().as_secs_f64();
        let gb = (fresh_total * 4) as f64 / 1e9;
        println!(
            "fresh buffers {:.2} GB/s, reused {:.2} GB/s, plain memcpy {:.2} GB/s",
            gb / fresh,
            gb / reused,
            gb / memcpy
        );
    }
}
