//! Packing burn's layers: the CPU paths read a module's weights back once, at load.

use burn::nn::Linear;
use burn::nn::conv::Conv1d;
use burn::tensor::Tensor;

use super::PackedLinear;

/// A tensor's values on the host as f32 (`None` if they cannot be read back).
pub(crate) fn host_values<const D: usize>(t: Tensor<D>) -> Option<Vec<f32>> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().ok()
}

impl PackedLinear {
    /// A `Linear` (weight [in, out] as burn holds it, optional bias).
    pub(crate) fn from_linear(linear: &Linear) -> Option<Self> {
        let [k, n] = linear.weight.dims();
        let bias = match &linear.bias {
            Some(b) => Some(host_values(b.val())?),
            None => None,
        };
        Self::new(&host_values(linear.weight.val())?, k, n, bias.as_deref())
    }

    /// A `Conv1d` without groups as a product over its unfolded taps: weight [out, in, k] →
    /// [k·in, out], tap-major (row j·in + c is tap j of input channel c), so the input is each
    /// frame's k taps side by side. A 1×1 conv is then a plain [in, out] product.
    pub(crate) fn from_conv1d(conv: &Conv1d) -> Option<Self> {
        let [out, inp, k] = conv.weight.dims();
        if conv.groups != 1 {
            return None;
        }
        let w = host_values(conv.weight.val())?;
        let unfolded: Vec<f32> = (0..k * inp)
            .flat_map(|jc| (0..out).map(move |o| (jc / inp, jc % inp, o)))
            .map(|(j, c, o)| w[(o * inp + c) * k + j])
            .collect();
        let bias = match &conv.bias {
            Some(b) => Some(host_values(b.val())?),
            None => None,
        };
        Self::new(&unfolded, k * inp, out, bias.as_deref())
    }
}
