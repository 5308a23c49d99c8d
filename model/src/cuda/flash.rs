//! Flash attention as a candle `CustomOp3` (q, k, v) with a backward.
//!
//! Inputs `(B, L, H, D)` bf16 contiguous, D ∈ {16, 32, 64, 128}; the mask is
//! given as one u32 tag per query and key token (`block·2 + noisy`, see
//! `mask::TokenTag::code`) plus the window, or absent (cross-attention).

use std::sync::Mutex;

use candle_core::backend::BackendStorage;
use candle_core::cuda_backend::cudarc::driver::sys::CUfunction_attribute;
use candle_core::cuda_backend::cudarc::driver::{LaunchConfig, PushKernelArg};
use candle_core::cuda_backend::{CudaStorage, WrapErr};
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor};
use half::bf16;

use super::{cuda_device, wrap, FLASH_PTX, FLASH_WG_PTX, THREADS};

/// Query and key tags of a masked attention, on the device (u32), and the window.
#[derive(Clone, Debug)]
pub struct FlashMask {
    pub q_tags: Tensor,
    pub k_tags: Tensor,
    pub window: usize,
}

// Tile geometry and dynamic shared memory, mirroring FwdCfg / BwdCfg in
// flash_attn.cu: 16-byte padded rows; the forward holds Q and two K/V
// buffers, the backward K, V, two Q/dO buffers, dSᵀ and two (lse, D) rows.
const BQ_FWD: usize = 64;
const BK_BWD: usize = 64;

fn bq_bwd(d: usize) -> usize {
    if d > 64 {
        32
    } else {
        64
    }
}

/// The key-tile backward for head width `d`: 64 keys, `bq_bwd` queries a
/// step, dQ by atomics or not at all (`BwdCfg<D>::SMEM`: K, V, two Q/dO
/// buffers and dSᵀ, rows padded by 16 bytes, and two (lse, D) rows); or,
/// `wgmma` (D = 64 and 128, no dQ: the deterministic backward), on warpgroup
/// MMAs (`nf_flash_bwd_wg_d{D}`, `WgBwdCfg<D>::SMEM`: unpadded, no dSᵀ).
fn bwd_tiles(d: usize, wgmma: bool) -> Tiles {
    let bq = bq_bwd(d);
    if wgmma {
        let smem = (2 * BK_BWD + 4 * bq) * d * 2 + 4 * bq * 4;
        return Tiles { name: format!("nf_flash_bwd_wg_d{d}"), rows: BK_BWD, smem, module: FLASH_WG_MODULE };
    }
    let smem = (2 * BK_BWD + 4 * bq) * (d + 8) * 2 + BK_BWD * (bq + 8) * 2 + 4 * bq * 4;
    Tiles { name: format!("nf_flash_bwd_d{d}"), rows: BK_BWD, smem, module: FLASH_MODULE }
}

/// A null device pointer: an argument the kernel is told not to touch (the
/// split partials of an unsplit forward, dQ of the deterministic backward).
const NULL: u64 = 0;

/// Which query tiles the forward and the deterministic dQ kernel take:
/// 64 queries, one 16-row tile a warp, or 128, two a warp (the `_mt2`
/// entries: `MT` = 2 in model/kernels/flash_attn.cu).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QueryRows {
    /// 128 with `kernels.flash_mt2` where such tiles still give every SM a
    /// block and the keys are not split, else 64.
    Auto,
    /// 128 whatever the shape (the kernel checks), the forward's key tiles
    /// as [`fwd_tiles`] chooses them.
    Tall,
    /// 128 with 64-key forward tiles at every head width (the kernel checks).
    TallKeys64,
    /// 64.
    Short,
}

impl QueryRows {
    fn tall(self, lq: usize, h: usize, b: usize, sms: usize) -> bool {
        match self {
            QueryRows::Auto => crate::kernels::current().flash_mt2 && lq.div_ceil(2 * BQ_FWD) * h * b >= sms,
            QueryRows::Tall | QueryRows::TallKeys64 => true,
            QueryRows::Short => false,
        }
    }

    /// 64-key forward tiles at D = 128 too: asked for, or `NF_FLASH_MT2_FWD_KEYS=64`.
    fn keys64(self) -> bool {
        static ENV: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        self == QueryRows::TallKeys64
            || *ENV.get_or_init(|| std::env::var("NF_FLASH_MT2_FWD_KEYS").as_deref() == Ok("64"))
    }
}

/// A query-tiled kernel: its name, query rows a tile, dynamic shared memory
/// and module (its name and PTX).
struct Tiles {
    name: String,
    rows: usize,
    smem: usize,
    module: (&'static str, &'static str),
}

const FLASH_MODULE: (&str, &str) = ("nf_flash", FLASH_PTX);
const FLASH_WG_MODULE: (&str, &str) = ("nf_flash_wg", FLASH_WG_PTX);

/// The forward kernel for head width `d`: 64-query tiles (at D = 128 with
/// 32-key tiles under `kernels.flash_k32`), or 128 (`tall`)
/// with 64-key tiles, but at D = 128 32-key ones (the 64-key kernel spills
/// registers there: ptxas, ~100 bytes a thread) unless `keys64`. Its shared
/// memory (`FwdCfg<D, MT, BK>::SMEM`): the Q tile and two K/V buffers,
/// rows padded by 16 bytes. `wgmma` (64-query tiles at D = 64 and 128): the
/// same tiles on warpgroup MMAs (`WgFwdCfg<D>::SMEM`: unpadded).
fn fwd_tiles(d: usize, tall: bool, keys64: bool, wgmma: bool) -> Tiles {
    if wgmma && !tall {
        let smem = (BQ_FWD + 4 * 64) * d * 2;
        return Tiles { name: format!("nf_flash_fwd_wg_d{d}"), rows: BQ_FWD, smem, module: FLASH_WG_MODULE };
    }
    let (name, rows, keys) = match (tall, d) {
        (false, 128) if k32() => ("nf_flash_fwd_k32_d128".to_string(), BQ_FWD, 32),
        (false, _) => (format!("nf_flash_fwd_d{d}"), BQ_FWD, 64),
        (true, 128) if !keys64 => ("nf_flash_fwd_mt2k32_d128".to_string(), 2 * BQ_FWD, 32),
        (true, _) => (format!("nf_flash_fwd_mt2_d{d}"), 2 * BQ_FWD, 64),
    };
    Tiles { name, rows, smem: (rows + 4 * keys) * (d + 8) * 2, module: FLASH_MODULE }
}

/// `kernels.flash_k32`: 32-key tiles for the one-tile-a-warp forward and
/// dQ kernels at D = 128 (3 blocks an SM).
fn k32() -> bool {
    crate::kernels::current().flash_k32
}

/// Whether head width `d` takes the wgmma kernels: `kernels.flash_wgmma`
/// on, and D = 64 or 128 (their only instances). The wgmma module is sm_90a
/// PTX, which loads only on compute capability 9.0 (H100, H200); elsewhere
/// the switch is an error naming the card's capability, not a failed module
/// load.
fn wgmma_on(dev: &candle_core::cuda_backend::CudaDevice, d: usize) -> Result<bool> {
    use candle_core::cuda_backend::cudarc::driver::sys::CUdevice_attribute as A;
    if !crate::kernels::current().flash_wgmma || !(d == 64 || d == 128) {
        return Ok(false);
    }
    static CAP: std::sync::OnceLock<(i32, i32)> = std::sync::OnceLock::new();
    let stream = dev.cuda_stream();
    let ctx = stream.context();
    let cap = *CAP.get_or_init(|| {
        let get = |a| ctx.attribute(a).unwrap_or(0);
        (get(A::CU_DEVICE_ATTRIBUTE_COMPUTE_CAPABILITY_MAJOR), get(A::CU_DEVICE_ATTRIBUTE_COMPUTE_CAPABILITY_MINOR))
    });
    if cap != (9, 0) {
        candle_core::bail!(
            "kernels.flash_wgmma (NF_FLASH_WGMMA): the wgmma flash kernels need compute capability 9.0 (sm_90a: H100, H200); this card is {}.{}",
            cap.0,
            cap.1
        );
    }
    Ok(true)
}

/// The deterministic dQ kernel for head width `d`: 64-query tiles (at D =
/// 128 with 32-key tiles under `kernels.flash_k32`), or 128 (`tall`) with
/// 32-key tiles at D = 128. Its shared memory
/// (`DqCfg<D, MT>::SMEM`): Q, dO and two K/V buffers. `wgmma` (64-query
/// tiles at D = 64 and 128): on warpgroup MMAs (`WgDqCfg<D>::SMEM`: unpadded).
fn dq_tiles(d: usize, tall: bool, wgmma: bool) -> Tiles {
    if wgmma && !tall {
        let smem = (2 * BQ_FWD + 4 * 64) * d * 2;
        return Tiles { name: format!("nf_flash_bwd_dq_wg_d{d}"), rows: BQ_FWD, smem, module: FLASH_WG_MODULE };
    }
    let (name, rows, keys) = if tall {
        (format!("nf_flash_bwd_dq_mt2_d{d}"), 2 * BQ_FWD, if d > 64 { 32 } else { 64 })
    } else if d == 128 && k32() {
        ("nf_flash_bwd_dq_k32_d128".to_string(), BQ_FWD, 32)
    } else {
        (format!("nf_flash_bwd_dq_d{d}"), BQ_FWD, 64)
    };
    Tiles { name, rows, smem: (2 * rows + 4 * keys) * (d + 8) * 2, module: FLASH_MODULE }
}

fn check(name: &str, l: &Layout, dt: DType) -> Result<(usize, usize, usize, usize)> {
    if dt != DType::BF16 {
        candle_core::bail!("flash attention: {name} must be bf16, got {dt:?}");
    }
    if !l.is_contiguous() {
        candle_core::bail!("flash attention: {name} must be contiguous (B, L, H, D)");
    }
    let d = l.shape().dims4()?;
    if ![16, 32, 64, 128].contains(&d.3) {
        candle_core::bail!("flash attention: head width {} is not one of 16, 32, 64, 128", d.3);
    }
    Ok(d)
}

/// How a forward splits its keys into ranges run side by side (split-KV)
/// and merged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KvSplits {
    /// `NF_FLASH_SPLITS`: unset or `auto` by shape, `1` one range (split-KV
    /// off), `N` N ranges.
    Env,
    /// As many as the shape needs ([`crate::kernels::flash_kv_splits`]).
    ByShape,
    /// Exactly this many (at most one per key tile).
    Fixed(usize),
}

impl KvSplits {
    fn count(self, blocks: usize, key_tiles: usize, sms: usize) -> usize {
        static ENV: std::sync::OnceLock<KvSplits> = std::sync::OnceLock::new();
        let n = match self {
            KvSplits::Env => {
                let env = *ENV.get_or_init(|| match std::env::var("NF_FLASH_SPLITS").as_deref() {
                    Err(_) | Ok("auto") => KvSplits::ByShape,
                    Ok(v) => v.parse().map_or(KvSplits::ByShape, KvSplits::Fixed),
                });
                return env.count(blocks, key_tiles, sms);
            }
            KvSplits::ByShape => crate::kernels::flash_kv_splits(blocks, key_tiles, sms),
            KvSplits::Fixed(n) => n,
        };
        n.clamp(1, key_tiles.max(1))
    }
}

/// The streaming multiprocessors of `dev`'s card (read once; 132 if the
/// driver does not say).
fn sm_count(dev: &candle_core::cuda_backend::CudaDevice) -> usize {
    use candle_core::cuda_backend::cudarc::driver::sys::CUdevice_attribute;
    static SMS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *SMS.get_or_init(|| {
        dev.cuda_stream()
            .context()
            .attribute(CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT)
            .map_or(132, |n| n.max(1) as usize)
    })
}

/// Kernel `t.name` of its module allowed `t.smem` bytes of dynamic shared
/// memory, and its launch over `tiles` tiles × `h` heads × `b` rows.
fn tiled_kernel(
    dev: &candle_core::cuda_backend::CudaDevice,
    t: &Tiles,
    (tiles, h, b): (usize, usize, usize),
) -> Result<(candle_core::cuda_backend::CudaFunc, LaunchConfig)> {
    let (name, smem) = (t.name.as_str(), t.smem);
    let func = dev.get_or_load_custom_func(name, t.module.0, t.module.1)?;
    func.set_attribute(CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES, smem as i32).w()?;
    let cfg = LaunchConfig {
        grid_dim: (tiles as u32, h as u32, b as u32),
        block_dim: (THREADS, 1, 1),
        shared_mem_bytes: smem as u32,
    };
    Ok((func, cfg))
}

/// One warp per row of `rows` (4 rows a block of [`THREADS`]): the combine
/// and `D = rowsum(dO ∘ O)` kernels.
fn warp_per_row(rows: usize) -> LaunchConfig {
    LaunchConfig { grid_dim: (rows.div_ceil(4) as u32, 1, 1), block_dim: (THREADS, 1, 1), shared_mem_bytes: 0 }
}

pub struct FlashAttn {
    scale: f32,
    mask: Option<FlashMask>,
    /// How the forward splits its keys.
    splits: KvSplits,
    /// The query tiles of the forward and of the deterministic dQ.
    rows: QueryRows,
    /// Log-sum-exp of the forward, (B, H, Lq) f32, kept for the backward.
    lse: Mutex<Option<Tensor>>,
}

impl FlashAttn {
    pub fn new(scale: f32, mask: Option<FlashMask>) -> Self {
        Self { scale, mask, splits: KvSplits::Env, rows: QueryRows::Auto, lse: Mutex::new(None) }
    }
}

/// Tag buffers (or a 1-element dummy when unmasked), and `has_mask`.
fn tag_views(
    mask: &Option<FlashMask>,
    dev: &candle_core::cuda_backend::CudaDevice,
) -> Result<(Tensor, Tensor, i32, i32)> {
    match mask {
        Some(m) => Ok((
            m.q_tags.to_dtype(DType::U32)?,
            m.k_tags.to_dtype(DType::U32)?,
            1,
            m.window.min(i32::MAX as usize) as i32,
        )),
        None => {
            let z = Tensor::zeros(1, DType::U32, &candle_core::Device::Cuda(dev.clone()))?;
            Ok((z.clone(), z, 0, 0))
        }
    }
}

macro_rules! slice_of {
    ($t:expr, $ty:ty) => {{
        let (st, l) = $t.storage_and_layout();
        let Storage::Cuda(cs) = &*st else { candle_core::bail!("expected a CUDA tensor") };
        let s = cs.as_cuda_slice::<$ty>()?.clone();
        let off = l.start_offset();
        (s, off)
    }};
}

impl CustomOp3 for FlashAttn {
    fn name(&self) -> &'static str {
        "nf-flash-attention"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        candle_core::bail!("flash attention runs on CUDA only; the CPU uses the composite path")
    }

    fn cuda_fwd(
        &self,
        q: &CudaStorage,
        ql: &Layout,
        k: &CudaStorage,
        kl: &Layout,
        v: &CudaStorage,
        vl: &Layout,
    ) -> Result<(CudaStorage, Shape)> {
        let (b, lq, h, d) = check("q", ql, q.dtype())?;
        let (b2, lk, h2, d2) = check("k", kl, k.dtype())?;
        let vd = check("v", vl, v.dtype())?;
        if (b2, h2, d2) != (b, h, d) || vd != (b2, lk, h2, d2) {
            candle_core::bail!("flash attention: q {:?}, k {:?}, v {:?} do not agree", ql.dims(), kl.dims(), vl.dims());
        }
        let dev = q.device().clone();
        let qs = q.as_cuda_slice::<bf16>()?.slice(ql.start_offset()..);
        let ks = k.as_cuda_slice::<bf16>()?.slice(kl.start_offset()..);
        let vs = v.as_cuda_slice::<bf16>()?.slice(vl.start_offset()..);
        // SAFETY: uninitialised until the forward kernel below writes it: one block
        // per query tile (64 or 128 rows, `fwd_tiles`) of every (head, batch) stores
        // all D values of each of its rows below Lq, so all B·Lq·H·D values, before
        // anything reads them.
        let out = unsafe { dev.alloc::<bf16>(b * lq * h * d) }?;
        // SAFETY: as `out`: the same blocks store the log-sum-exp of every
        // (b, h, query < Lq) row, B·H·Lq values.
        let lse = unsafe { dev.alloc::<f32>(b * h * lq) }?;
        let (qt, kt, has_mask, window) = tag_views(&self.mask, &dev)?;
        let (qts, qto) = slice_of!(qt, u32);
        let (kts, kto) = slice_of!(kt, u32);
        let (qts, kts) = (qts.slice(qto..), kts.slice(kto..));
        let sms = sm_count(&dev);
        let splits = self.splits.count(lq.div_ceil(BQ_FWD) * h * b, lk.div_ceil(64), sms);
        let tiles = fwd_tiles(d, splits == 1 && self.rows.tall(lq, h, b, sms), self.rows.keys64(), wgmma_on(&dev, d)?);
        // SAFETY: with splits > 1 every block of the forward stores its split's D
        // partial values and log-sum-exp of each row below Lq (splits·B·Lq·H·D and
        // splits·B·H·Lq values), which the combine kernel reads only after it. One
        // split allocates nothing: the kernel gets null pointers it never touches.
        let mut parts = if splits > 1 {
            unsafe { Some((dev.alloc::<f32>(splits * b * lq * h * d)?, dev.alloc::<f32>(splits * b * h * lq)?)) }
        } else {
            None
        };
        let (func, cfg) = tiled_kernel(&dev, &tiles, (lq.div_ceil(tiles.rows) * splits, h, b))?;
        let (hh, lqi, lki, si) = (h as i32, lq as i32, lk as i32, splits as i32);
        let mut out = out;
        let mut lse = lse;
        let mut bld = func.builder();
        bld.arg(&qs).arg(&ks).arg(&vs).arg(&mut out).arg(&mut lse).arg(&qts).arg(&kts);
        bld.arg(&has_mask).arg(&window).arg(&self.scale).arg(&hh).arg(&lqi).arg(&lki);
        bld.arg(&si);
        match &mut parts {
            Some((opart, lpart)) => bld.arg(opart).arg(lpart),
            None => bld.arg(&NULL).arg(&NULL),
        };
        // SAFETY: the arguments follow `nf_flash_fwd[_mt2|_mt2k32|_wg]_d{D}`'s signature (see `cuda`'s
        // module doc). `check` found q, k, v contiguous bf16 (B, L, H, D) with D one of
        // the compiled widths and their shapes agreeing, so each slice holds the
        // B·L·H·D values the kernel may read (it loads rows below Lq / Lk only). The
        // tags are read only with has_mask = 1, at indices below Lq and Lk:
        // `AttnMask::codes` builds one per query and one per key of the attention it
        // masks (`ops::attention_blhd`); their lengths are not checked here. The
        // unmasked 1-value dummy is never read. The grid has `splits` blocks per
        // query tile; with splits > 1 each writes its own range of the partials
        // (sized above) and not O or LSE, with one split O and LSE and never the
        // (null) partials; only the 64-query kernels are split. The dynamic shared
        // memory (`FwdCfg::SMEM` or `WgFwdCfg::SMEM` of the kernel `fwd_tiles`
        // named, for its tiles) was allowed just above.
        unsafe { bld.launch(cfg) }.w()?;
        if let Some((opart, lpart)) = &parts {
            let comb = dev.get_or_load_custom_func("nf_flash_fwd_combine", "nf_flash", FLASH_PTX)?;
            let cfg = warp_per_row(b * lq * h);
            let (bi, di) = (b as i32, d as i32);
            let mut bld = comb.builder();
            bld.arg(opart).arg(lpart).arg(&mut out).arg(&mut lse);
            bld.arg(&si).arg(&bi).arg(&hh).arg(&lqi).arg(&di);
            // SAFETY: `nf_flash_fwd_combine(Opart, Lpart, O, LSE, splits, B, H, Lq, D)`:
            // one warp per (b, query, head) row below B·Lq·H reads the `splits`
            // partials the forward above wrote (sized just above) and stores that
            // row's D outputs and its log-sum-exp, so every value of `out` and `lse`.
            unsafe { bld.launch(cfg) }.w()?;
        }
        *self.lse.lock().unwrap_or_else(|p| p.into_inner()) = Some(wrap(lse, &dev, (b, h, lq)));
        Ok((CudaStorage::wrap_cuda_slice(out, dev), Shape::from((b, lq, h, d))))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        o: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let lse = self.lse.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let Some(lse) = lse else { candle_core::bail!("flash attention backward without its forward") };
        let dev = cuda_device(q)?;
        let (b, lq, h, d) = q.dims4()?;
        let lk = k.dims()[1];
        let dout = grad.to_dtype(DType::BF16)?.contiguous()?;
        let (q, k, v, o) = (q.contiguous()?, k.contiguous()?, v.contiguous()?, o.contiguous()?);
        // D_i = rowsum(dO ∘ O)
        let dvec = dev.alloc_zeros::<f32>(b * h * lq)?;
        let mut dvec = dvec;
        {
            let (dos, doo) = slice_of!(dout, bf16);
            let (os, oo) = slice_of!(o, bf16);
            let (dos, os) = (dos.slice(doo..), os.slice(oo..));
            let func = dev.get_or_load_custom_func("nf_flash_bwd_dot", "nf_flash", FLASH_PTX)?;
            let cfg = warp_per_row(b * lq * h);
            let (bi, hi, li, di) = (b as i32, h as i32, lq as i32, d as i32);
            let mut bld = func.builder();
            bld.arg(&dos).arg(&os).arg(&mut dvec).arg(&bi).arg(&hi).arg(&li).arg(&di);
            // SAFETY: `nf_flash_bwd_dot(dO, O, Dv, B, H, L, D)`: dout and o are
            // contiguous bf16 (B, Lq, H, D) (made so above; dout is the gradient of this
            // op's output, so of its shape), one warp per row below B·Lq·H, and `dvec`
            // holds B·H·Lq f32.
            unsafe { bld.launch(cfg) }.w()?;
        }
        // dQ: f32 zeros for the key-tile kernel's atomic adds, or (deterministic)
        // nothing there and bf16 from the query-tile kernel after it
        let atomic = crate::kernels::current().atomic_dq;
        let mut dq = if atomic { Some(dev.alloc_zeros::<f32>(b * lq * h * d)?) } else { None };
        // the wgmma kernels: the deterministic backward at D = 64 and 128
        let wgmma = !atomic && wgmma_on(&dev, d)?;
        // dK and dV: every in-range row is written by the kernel, in bf16
        // SAFETY: uninitialised until the backward kernel below writes it: after its
        // loop over query tiles every block stores all D values of each row of its
        // key tile (64 keys, or 128 on 2-D warp tiles) below Lk (zeros for keys no
        // query attends), so all B·Lk·H·D values, before anything reads them.
        let mut dk = unsafe { dev.alloc::<bf16>(b * lk * h * d) }?;
        // SAFETY: as `dk`: the same stores.
        let mut dv = unsafe { dev.alloc::<bf16>(b * lk * h * d) }?;
        let (qs, qo) = slice_of!(q, bf16);
        let (ks, ko) = slice_of!(k, bf16);
        let (vs, vo) = slice_of!(v, bf16);
        let (dos, doo) = slice_of!(dout, bf16);
        let (ls, lo) = slice_of!(lse, f32);
        let (qt, kt, has_mask, window) = tag_views(&self.mask, &dev)?;
        let (qts, qto) = slice_of!(qt, u32);
        let (kts, kto) = slice_of!(kt, u32);
        let (qs, ks, vs, dos, ls) = (qs.slice(qo..), ks.slice(ko..), vs.slice(vo..), dos.slice(doo..), ls.slice(lo..));
        let (qts, kts) = (qts.slice(qto..), kts.slice(kto..));
        let (hh, lqi, lki) = (h as i32, lq as i32, lk as i32);
        let t = bwd_tiles(d, wgmma);
        let (func, cfg) = tiled_kernel(&dev, &t, (lk.div_ceil(BK_BWD), h, b))?;
        let mut bld = func.builder();
        bld.arg(&qs).arg(&ks).arg(&vs).arg(&dos).arg(&ls).arg(&dvec);
        match &mut dq {
            Some(dq) => {
                bld.arg(dq);
            }
            None if !wgmma => {
                bld.arg(&NULL);
            }
            None => {}
        };
        bld.arg(&mut dk).arg(&mut dv);
        bld.arg(&qts).arg(&kts).arg(&has_mask).arg(&window).arg(&self.scale).arg(&hh).arg(&lqi).arg(&lki);
        // SAFETY: the arguments follow `nf_flash_bwd_d{D}`'s signature, or
        // `nf_flash_bwd_wg_d{D}`'s (the same without dQ). q, k, v,
        // dout and o are contiguous bf16 of the forward's shapes (D was checked
        // there); `ls` is this op's own forward log-sum-exp (B, H, Lq), `dvec` the
        // row dots above, `dq` B·Lq·H·D f32 zeros for the kernel's atomic adds
        // (or null: the kernel then skips dQ and never touches it), `dk` and `dv`
        // B·Lk·H·D. The tags hold as in the forward, and the dynamic shared
        // memory (`bwd_tiles`: `BwdCfg::SMEM` or `WgBwdCfg::SMEM`) was allowed just above.
        unsafe { bld.launch(cfg) }.w()?;
        let dq = match dq {
            Some(dq) => wrap(dq, &dev, (b, lq, h, d)).to_dtype(DType::BF16)?,
            None => {
                // SAFETY: uninitialised until the dQ kernel below writes it: one block
                // per query tile (64 or 128 rows, `dq_tiles`) of every (head, batch)
                // stores all D values of each of its rows below Lq, so all B·Lq·H·D
                // values, before anything reads them.
                let mut dq = unsafe { dev.alloc::<bf16>(b * lq * h * d) }?;
                let t = dq_tiles(d, self.rows.tall(lq, h, b, sm_count(&dev)), wgmma);
                let (func, cfg) = tiled_kernel(&dev, &t, (lq.div_ceil(t.rows), h, b))?;
                let mut bld = func.builder();
                bld.arg(&qs).arg(&ks).arg(&vs).arg(&dos).arg(&ls).arg(&dvec).arg(&mut dq);
                bld.arg(&qts).arg(&kts).arg(&has_mask).arg(&window).arg(&self.scale).arg(&hh).arg(&lqi).arg(&lki);
                // SAFETY: `nf_flash_bwd_dq[_mt2|_wg]_d{D}(Q, K, V, dO, LSE, Dv, dQ, qtag, ktag,
                // has_mask, window, scale, H, Lq, Lk)`: the same inputs as the key-tile
                // kernel above (shapes, tags, the forward's log-sum-exp and the row
                // dots), `dq` B·Lq·H·D bf16; the dynamic shared memory (`DqCfg::SMEM` or `WgDqCfg::SMEM`
                // of the kernel `dq_tiles` named) was allowed just above.
                unsafe { bld.launch(cfg) }.w()?;
                wrap(dq, &dev, (b, lq, h, d))
            }
        };
        Ok((Some(dq), Some(wrap(dk, &dev, (b, lk, h, d))), Some(wrap(dv, &dev, (b, lk, h, d)))))
    }
}

/// `softmax(q·kᵀ/√D + mask)·v` for `(B, L, H, D)` bf16 tensors on CUDA.
pub fn flash_attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&FlashMask>) -> Result<Tensor> {
    flash_attention_split(q, k, v, mask, KvSplits::Env)
}

/// [`flash_attention`] with the forward's key ranges chosen as `splits`
/// says (the kernel checks and their timings).
pub fn flash_attention_split(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&FlashMask>,
    splits: KvSplits,
) -> Result<Tensor> {
    flash_attention_tiled(q, k, v, mask, splits, QueryRows::Auto)
}

/// [`flash_attention`] with the forward's key ranges and the query tiles of
/// the forward and the deterministic dQ chosen as given (the kernel checks
/// and their timings).
pub fn flash_attention_tiled(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&FlashMask>,
    splits: KvSplits,
    rows: QueryRows,
) -> Result<Tensor> {
    let d = q.dims4()?.3;
    let mut op = FlashAttn::new(1.0 / (d as f32).sqrt(), mask.cloned());
    op.splits = splits;
    op.rows = rows;
    q.contiguous()?.apply_op3(&k.contiguous()?, &v.contiguous()?, op)
}
