//! AdaLN transformer block with causal TISA self-attention, and the final AdaLN layer.

use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{gelu_approximate, silu, softmax};
use burn::tensor::{Device, Tensor, TensorData};

use super::tisa::Tisa;

/// x·(1 + scale) + shift, per token.
pub fn modulate(x: Tensor<3>, shift: Tensor<3>, scale: Tensor<3>) -> Tensor<3> {
    x.clone() * scale + x + shift
}

/// LayerNorm without affine parameters (eps 1e-6), as in DiT.
pub fn plain_layer_norm(dim: usize, device: &Device) -> LayerNorm {
    LayerNormConfig::new(dim).with_epsilon(1e-6).with_bias(false).init(device).no_grad_gamma()
}

trait NoGradGamma {
    fn no_grad_gamma(self) -> Self;
}

impl NoGradGamma for LayerNorm {
    /// A frozen unit scale stands in for "no affine".
    fn no_grad_gamma(mut self) -> Self {
        self.gamma = Param::from_tensor(self.gamma.val()).set_require_grad(false);
        self
    }
}

/// Linear whose weight and bias start at zero (adaLN-Zero) or at the default init.
pub fn linear(d_in: usize, d_out: usize, zero: bool, device: &Device) -> Linear {
    let mut cfg = LinearConfig::new(d_in, d_out);
    if zero {
        cfg = cfg.with_initializer(Initializer::Zeros);
    }
    cfg.init(device)
}

/// Splits the last dimension into `N` equal parts.
fn split_last<const N: usize>(x: &Tensor<3>) -> [Tensor<3>; N] {
    let w = x.dims()[2] / N;
    std::array::from_fn(|i| x.clone().narrow(2, i * w, w))
}

/// Additive causal mask: 0 where frame i may attend to frame j (j ≤ i), −1e9 elsewhere.
pub fn causal_bias(t: usize, device: &Device) -> Tensor<2> {
    let data: Vec<f32> = (0..t).flat_map(|i| (0..t).map(move |j| if j > i { -1e9 } else { 0.0 })).collect();
    Tensor::from_data(TensorData::new(data, [t, t]), device)
}

/// One AdaLN block: per-token shift/scale/gate from the condition around causal attention and
/// an MLP.
#[derive(Module, Debug)]
pub struct AdaLnBlock {
    norm: LayerNorm,
    modulation: Linear,
    qkv: Linear,
    out: Linear,
    tisa: Tisa,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
}

impl AdaLnBlock {
    /// Width `hidden`, `heads` heads, MLP `hidden × mlp_ratio`.
    pub fn new(hidden: usize, heads: usize, mlp_ratio: f64, tisa_kernels: usize, zero_init: bool, device: &Device) -> Self {
        let mlp = (hidden as f64 * mlp_ratio).round() as usize;
        Self {
            norm: plain_layer_norm(hidden, device),
            modulation: linear(hidden, 6 * hidden, zero_init, device),
            qkv: LinearConfig::new(hidden, 3 * hidden).init(device),
            out: LinearConfig::new(hidden, hidden).init(device),
            tisa: Tisa::new(tisa_kernels, heads, device),
            fc1: LinearConfig::new(hidden, mlp).init(device),
            fc2: LinearConfig::new(mlp, hidden).init(device),
            heads,
        }
    }

    /// The block's TISA scorer.
    pub fn tisa(&self) -> &Tisa {
        &self.tisa
    }

    /// TISA scores plus the causal mask, [h, T, T]. Constant while sampling a clip, so it is
    /// computed once per condition rather than once per step.
    pub fn attention_bias(&self, causal: Tensor<2>) -> Tensor<3> {
        let t = causal.dims()[0];
        self.tisa.scores(t) + causal.unsqueeze_dim::<3>(0)
    }

    /// `x`, `c`: [B, T, H]; `bias`: [h, T, T] from [`attention_bias`](Self::attention_bias).
    pub fn forward(&self, x: Tensor<3>, c: Tensor<3>, bias: Tensor<3>) -> Tensor<3> {
        let m = self.modulation.forward(silu(c));
        let [shift1, scale1, gate1, shift2, scale2, gate2] = split_last::<6>(&m);
        let h = self.attention(modulate(self.norm.forward(x.clone()), shift1, scale1), bias);
        let x = x + gate1 * h;
        let h = self.fc2.forward(gelu_approximate(self.fc1.forward(modulate(self.norm.forward(x.clone()), shift2, scale2))));
        x + gate2 * h
    }

    /// Causal multi-head attention with TISA scores; [B, T, H] → [B, T, H].
    pub fn attention(&self, x: Tensor<3>, bias: Tensor<3>) -> Tensor<3> {
        let [b, t, d] = x.dims();
        let h = self.heads;
        let dh = d / h;
        let qkv = self.qkv.forward(x).reshape([b, t, 3, h, dh]).permute([2, 0, 3, 1, 4]); // [3, B, h, T, dh]
        let q = qkv.clone().narrow(0, 0, 1).squeeze_dim::<4>(0);
        let k = qkv.clone().narrow(0, 1, 1).squeeze_dim::<4>(0);
        let v = qkv.narrow(0, 2, 1).squeeze_dim::<4>(0);
        let logits = q.matmul(k.swap_dims(2, 3)) * (1.0 / (dh as f64).sqrt()) + bias.unsqueeze_dim::<4>(0);
        let y = softmax(logits, 3).matmul(v);
        self.out.forward(y.swap_dims(1, 2).reshape([b, t, d]))
    }
}

/// Final AdaLN layer: per-token shift/scale from the condition, then the k=1 decoder.
#[derive(Module, Debug)]
pub struct FinalLayer {
    norm: LayerNorm,
    modulation: Linear,
    decoder: Linear,
}

impl FinalLayer {
    /// H → D.
    pub fn new(hidden: usize, channels: usize, zero_init: bool, device: &Device) -> Self {
        Self {
            norm: plain_layer_norm(hidden, device),
            modulation: linear(hidden, 2 * hidden, zero_init, device),
            decoder: linear(hidden, channels, zero_init, device),
        }
    }

    /// `x`, `c`: [B, T, H] → ε̂ [B, T, D].
    pub fn forward(&self, x: Tensor<3>, c: Tensor<3>) -> Tensor<3> {
        let [shift, scale] = split_last::<2>(&self.modulation.forward(silu(c)));
        self.decoder.forward(modulate(self.norm.forward(x), shift, scale))
    }
}
