//! Host batches copied to the device through pinned (page-locked) buffers:
//! the host writes a buffer and queues the copy on the device's stream
//! without waiting for the work ahead of it, so the trainer can upload the
//! next batch while the current step's kernels run.

use candle_core::cuda_backend::cudarc::driver::PinnedHostSlice;
use candle_core::cuda_backend::{CudaDevice, WrapErr};
use candle_core::{DType, Result, Storage, Tensor};

use super::wrap;

/// One pinned buffer per slot (latents, text, actions…), kept across steps.
/// A buffer is rewritten only once the copy that read it has completed
/// (`as_mut_slice` waits on the copy's event), so a queued copy never reads
/// a half-written buffer.
#[derive(Default)]
pub struct Uploader {
    slots: Vec<Option<PinnedHostSlice<f32>>>,
}

// SAFETY: the pinned buffers are plain host memory owned by this struct; cudarc
// marks them !Send only because they hold a raw pointer. Every use goes through
// `&mut self`, and the CUDA context they belong to may be used from any thread.
unsafe impl Send for Uploader {}

impl Uploader {
    /// `t` (a contiguous f32 host tensor) on `dev`, through pinned buffer
    /// `slot`. Other dtypes and layouts take candle's (pageable) copy.
    pub fn upload(&mut self, slot: usize, t: &Tensor, dev: &CudaDevice) -> Result<Tensor> {
        let n = t.elem_count();
        if t.dtype() != DType::F32 || !t.is_contiguous() || n == 0 {
            return t.to_device(&candle_core::Device::Cuda(dev.clone()));
        }
        if self.slots.len() <= slot {
            self.slots.resize_with(slot + 1, || None);
        }
        let buf = match &mut self.slots[slot] {
            Some(b) if b.len() == n => b,
            entry => {
                // SAFETY: pinned host memory for n f32 values; every value is written
                // below before the copy reads it.
                *entry = Some(unsafe { dev.cuda_stream().context().alloc_pinned::<f32>(n) }.w()?);
                entry.as_mut().expect("just set")
            }
        };
        {
            let (storage, layout) = t.storage_and_layout();
            let Storage::Cpu(cpu) = &*storage else {
                candle_core::bail!("Uploader::upload: expected a host tensor, got one on {:?}", t.device())
            };
            let src = &cpu.as_slice::<f32>()?[layout.start_offset()..layout.start_offset() + n];
            buf.as_mut_slice().w()?.copy_from_slice(src);
        }
        // SAFETY: n values, written in full by the copy queued next on the same stream.
        let mut dst = unsafe { dev.alloc::<f32>(n) }?;
        dev.memcpy_htod(buf, &mut dst)?;
        Ok(wrap(dst, dev, t.shape().clone()))
    }
}
