//! Plumbing every fused CPU kernel shares: whether a tensor is one the kernels take (flex, with
//! or without autodiff, f32), and its data as contiguous f32.

use burn::backend::TensorMetadata;
use burn::backend::flex::FlexTensor;
use burn::tensor::{DType, Device, Tensor, TensorData};

/// The kernels run on flex (with or without autodiff) in f32.
pub(crate) fn on_flex_f32<const D: usize>(x: &Tensor<D>) -> bool {
    let device = x.device();
    x.dtype() == DType::F32 && (device == Device::flex() || device == Device::flex().autodiff())
}

/// [`on_flex_f32`] for `x`, with the module parameter `param` on the same device: the kernels
/// take all their operands as one backend's, and mixed ones are misread, not refused.
pub(crate) fn on_flex_f32_with<const D: usize, const E: usize>(
    x: &Tensor<D>,
    param: &Tensor<E>,
) -> bool {
    on_flex_f32(x) && param.device() == x.device()
}

/// `t` as contiguous f32 data, what every fused CPU kernel (here, `norm_act`, `layer_norm`,
/// `activation`, `adam`) reads.
pub(crate) fn f32_data(t: &FlexTensor) -> FlexTensor {
    assert_eq!(
        t.dtype(),
        DType::F32,
        "the fused CPU kernels take f32 tensors"
    );
    t.to_contiguous()
}

/// A tensor shaped like `like` and two 1-d vectors (per channel, per row), as the kernels
/// return them.
pub(crate) fn with_vector_pair(
    values: Vec<f32>,
    like: &FlexTensor,
    a: Vec<f32>,
    b: Vec<f32>,
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let c = a.len();
    (
        FlexTensor::from_data(TensorData::new(values, like.shape().to_vec())),
        FlexTensor::from_data(TensorData::new(a, [c])),
        FlexTensor::from_data(TensorData::new(b, [c])),
    )
}

/// A per-channel vector's values (`[channels]`), as f32.
pub(crate) fn channel_values(t: &FlexTensor) -> Vec<f32> {
    f32_data(t).storage::<f32>().to_vec()
}
