//! A parameter's stored gradient holds no activation: vendored candle's
//! backward detaches what it stores (NF-PATCH.md). The fused Linear
//! (`cuda::gemm::LinearBias`) takes the weight as its own argument and
//! computes `dW = dyᵀ·x` from the layer's input; stored with its op, that
//! gradient kept `x` and `dy` alive until the optimizer took it — every
//! Linear input of the step past the end of the backward, and with
//! recomputed blocks every recomputed activation (measured on an H200:
//! recomputation saved no memory). This reproduces that op shape on the CPU.

use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Result, Shape, Tensor, Var};

/// y = x (a copy), with the backward of a Linear's weight: dx = dy, dW = dyᵀ·x.
struct WeightFromInput;

impl CustomOp2 for WeightFromInput {
    fn name(&self) -> &'static str {
        "weight-from-input"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        let v = s.as_slice::<f32>()?;
        let v = v[l.start_offset()..l.start_offset() + l.shape().elem_count()].to_vec();
        Ok((CpuStorage::F32(v), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _w: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(dy.clone()), Some(dy.t()?.matmul(x)?)))
    }
}

#[test]
fn a_stored_weight_gradient_keeps_no_activation_alive() {
    let dev = Device::Cpu;
    let w = Var::ones((3, 3), DType::F32, &dev).unwrap();
    let inp = Var::ones((4, 3), DType::F32, &dev).unwrap();
    let x = (inp.as_tensor() * 2.0).unwrap(); // an activation: tracked, not a leaf
    let y = x.apply_op2(w.as_tensor(), WeightFromInput).unwrap();
    let loss = y.sqr().unwrap().sum_all().unwrap();
    let grads = loss.backward_release().unwrap();
    drop((y, loss));
    let gw = grads.get(w.as_tensor()).expect("the weight has a gradient");
    assert!(!gw.track_op(), "the stored gradient carries the op that made it");
    // only this test's handle on the activation is left (the gradient's op held another)
    assert_eq!(x.handle_count(), 1, "something besides the test still holds the activation");
    assert_eq!(gw.to_vec2::<f32>().unwrap()[0][0], 4.0 * 2.0 * 2.0 * 2.0);
}
