//! Downsampler: aligns 50 Hz audio tokens to gesture frames with one kernel-201 conv.
//!
//! Tokens are first resampled (linear interpolation) onto a grid of 2·fps positions per second,
//! position m at m / (2·fps) s, so that any clip of s seconds yields exactly round(s·fps)
//! frames. The conv then runs with stride 2 and padding k/2: output frame t is centred on grid
//! position 2t, the frame's own time t / fps.

use std::ops::Range;

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, PaddingConfig1d};
use burn::tensor::activation::leaky_relu;
use burn::tensor::module::conv1d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Int, Tensor, TensorData};

/// Start of token 0's window centre, in seconds (a 400-sample window at 16 kHz).
pub const TOKEN_CENTRE_OFFSET: f64 = 0.0125;
/// Token hop in seconds.
pub const TOKEN_HOP: f64 = 0.02;
/// The LayerNorm's epsilon (burn's default, named so that the CPU path uses the same).
pub(crate) const NORM_EPS: f64 = 1e-5;

/// Conv1d(D' → H, k, stride 2) → LayerNorm → LeakyReLU(0.2) → Dropout.
#[derive(Module, Debug)]
pub struct Downsampler {
    pub(crate) conv: Conv1d,
    pub(crate) norm: LayerNorm,
    dropout: Dropout,
}

impl Downsampler {
    /// `audio_dim` → `hidden` with an odd `kernel`.
    pub fn new(audio_dim: usize, hidden: usize, kernel: usize, dropout: f64, device: &Device) -> Self {
        Self {
            conv: Conv1dConfig::new(audio_dim, hidden, kernel)
                .with_stride(2)
                .with_padding(PaddingConfig1d::Explicit(kernel / 2, kernel / 2))
                .init(device),
            norm: LayerNormConfig::new(hidden).with_epsilon(NORM_EPS).init(device),
            dropout: DropoutConfig::new(dropout).init(),
        }
    }

    /// `tokens`: [B, T', D'] (all of one length) → z_l: [B, frames, H].
    pub fn forward(&self, tokens: Tensor<3>, frames: usize, fps: f64) -> Tensor<3> {
        self.forward_frames(tokens, frames, fps, 0..frames)
    }

    /// Frames `range` of [`forward`](Self::forward)'s output, computed from only the grid
    /// positions they read (2t ± k/2): [B, range.len(), H].
    pub fn forward_frames(&self, tokens: Tensor<3>, frames: usize, fps: f64, range: Range<usize>) -> Tensor<3> {
        let half = (self.conv.kernel_size / 2) as i64;
        let positions = 2 * frames as i64;
        let lo = 2 * range.start as i64 - half;
        let hi = (2 * range.end as i64 - 2 + half + 1).max(lo);
        let (p0, p1) = (lo.clamp(0, positions), hi.clamp(0, positions));
        let grid = resample_tokens_at(tokens, p0 as usize..p1.max(p0) as usize, 2.0 * fps);
        let pad = ((p0 - lo) as usize, (hi - p1.max(p0)) as usize);
        let options = ConvOptions::new_with_padding([self.conv.stride], [pad], [self.conv.dilation], self.conv.groups);
        let y = conv1d(grid.swap_dims(1, 2), self.conv.weight.val(), self.conv.bias.as_ref().map(|b| b.val()), options)
            .swap_dims(1, 2);
        self.dropout.forward(leaky_relu(self.norm.forward(y), 0.2))
    }

    /// The conv's weight laid out for [`forward_unfolded`](Self::forward_unfolded):
    /// [k·D', H], row j·D' + c holding tap j of input channel c.
    pub fn unfolded_weight(&self) -> Tensor<2> {
        let [hidden, c, k] = self.conv.weight.dims();
        self.conv.weight.val().permute([2, 1, 0]).reshape([k * c, hidden])
    }

    /// [`forward_frames`](Self::forward_frames) as one product over the unfolded windows:
    /// about three times faster than the backend's direct conv on a CPU (which was most of a
    /// short line's first chunk). `weight` is [`unfolded_weight`](Self::unfolded_weight),
    /// made once per model. Inference only (dense-conv groups of 1).
    pub fn forward_unfolded(
        &self,
        tokens: Tensor<3>,
        frames: usize,
        fps: f64,
        range: Range<usize>,
        weight: &Tensor<2>,
    ) -> Tensor<3> {
        let k = self.conv.kernel_size;
        let half = (k / 2) as i64;
        let positions = 2 * frames as i64;
        let [b, _, c] = tokens.dims();
        let n = range.len();
        let device = tokens.device();
        let lo = 2 * range.start as i64 - half;
        let hi = (2 * range.end as i64 - 2 + half + 1).max(lo);
        let (p0, p1) = (lo.clamp(0, positions), hi.clamp(0, positions).max(lo.clamp(0, positions)));
        let valid = (p1 - p0) as usize;
        // The grid positions read, then one zero row that every padding tap points at.
        let grid = resample_tokens_at(tokens, p0 as usize..p1 as usize, 2.0 * fps).pad((0, 0, 0, 1), 0.0);
        let (stride, dilation) = (self.conv.stride as i64, self.conv.dilation as i64);
        let idx: Vec<i64> = (0..n as i64)
            .flat_map(|t| {
                (0..k as i64).map(move |j| {
                    let p = lo + stride * t + j * dilation;
                    if p < p0 || p >= p1 { valid as i64 } else { p - p0 }
                })
            })
            .collect();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [n * k]), &device);
        let windows = grid.select(1, idx).reshape([b, n, k * c]);
        let hidden = weight.dims()[1];
        let y = windows.matmul(weight.clone().unsqueeze_dim::<3>(0));
        let y = match &self.conv.bias {
            Some(bias) => y + bias.val().reshape([1, 1, hidden]),
            None => y,
        };
        self.dropout.forward(leaky_relu(self.norm.forward(y), 0.2))
    }
}

/// Linear interpolation of `tokens` [B, T', C] at positions m / rate s, m < `positions`
/// (clamped at the ends): [B, positions, C].
pub fn resample_tokens(tokens: Tensor<3>, positions: usize, rate: f64) -> Tensor<3> {
    resample_tokens_at(tokens, 0..positions, rate)
}

/// [`resample_tokens`] at positions `range` only: [B, range.len(), C].
pub fn resample_tokens_at(tokens: Tensor<3>, range: Range<usize>, rate: f64) -> Tensor<3> {
    let [_, t_in, _] = tokens.dims();
    let device = tokens.device();
    let positions = range.len();
    let mut i0 = Vec::with_capacity(positions);
    let mut i1 = Vec::with_capacity(positions);
    let mut w1 = Vec::with_capacity(positions);
    let last = t_in.saturating_sub(1) as f64;
    for m in range {
        let u = ((m as f64 / rate - TOKEN_CENTRE_OFFSET) / TOKEN_HOP).clamp(0.0, last);
        let lo = u.floor();
        i0.push(lo as i64);
        i1.push((lo as usize + 1).min(t_in.saturating_sub(1)) as i64);
        w1.push((u - lo) as f32);
    }
    let idx = |v: Vec<i64>| Tensor::<1, Int>::from_data(TensorData::new(v, [positions]), &device);
    let w1 = Tensor::<1>::from_data(TensorData::new(w1, [positions]), &device).reshape([1, positions, 1]);
    let a = tokens.clone().select(1, idx(i0));
    let b = tokens.select(1, idx(i1));
    a.clone() + (b - a) * w1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pieces_with_explicit_padding_are_the_modules_conv() {
        let device = Device::flex();
        let ds = Downsampler::new(6, 5, 201, 0.0, &device);
        let mut r = crate::noise::Xoshiro::new(4);
        let t_in = 150;
        let tokens = Tensor::<3>::from_data(
            TensorData::new((0..t_in * 6).map(|_| r.normal() as f32).collect::<Vec<_>>(), [1, t_in, 6]),
            &device,
        );
        let frames = 61;
        // The reference: the module's own conv (padding k/2 each side) over the whole grid.
        let grid = resample_tokens(tokens.clone(), 2 * frames, 40.0);
        let conv = ds.conv.forward(grid.swap_dims(1, 2)).swap_dims(1, 2);
        let want =
            leaky_relu(ds.norm.forward(conv), 0.2).into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
        let got =
            ds.forward(tokens.clone(), frames, 20.0).into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
        let worst = crate::testing::max_abs_diff(&want, &got);
        assert_eq!(got.len(), frames * 5);
        assert!(worst < 1e-5, "the piecewise conv differs from the module's by {worst}");
        // A piece in the middle is the same frames of the whole, by the conv and unfolded.
        let piece = ds
            .forward_frames(tokens.clone(), frames, 20.0, 20..33)
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("f32");
        assert!(piece.iter().zip(&got[20 * 5..33 * 5]).all(|(a, b)| (a - b).abs() < 1e-5));
        let w = ds.unfolded_weight();
        for range in [0..61, 0..7, 20..33, 55..61] {
            let u = ds
                .forward_unfolded(tokens.clone(), frames, 20.0, range.clone(), &w)
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .expect("f32");
            let worst = crate::testing::max_abs_diff(&u, &got[range.start * 5..range.end * 5]);
            assert!(worst < 1e-5, "unfolded {range:?} differs by {worst}");
        }
    }
}
