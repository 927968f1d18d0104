//! TISA (Wennberg & Henter 2021): translation-invariant self-attention position scores.
//!
//! Each head adds F_{ij} = f(j − i) to its logits, f(k) = Σ_s a_s·exp(−|b_s|·(k − c_s)²).
//! No absolute positions anywhere, so any sequence length works.

use burn::module::{Module, Param};
use burn::tensor::{Device, Int, Tensor, TensorData};

/// Additive mask value for a key a query may not see (exp underflows to exactly 0).
pub const MASKED: f32 = -1e9;

/// Learned radial-basis position scorer, [S kernels × heads].
#[derive(Module, Debug)]
pub struct Tisa {
    /// a_s per head, [S, h].
    pub amplitude: Param<Tensor<2>>,
    /// b_s per head, [S, h] (used as |b|).
    pub sharpness: Param<Tensor<2>>,
    /// c_s per head, [S, h], in frames of j − i.
    pub offset: Param<Tensor<2>>,
}

impl Tisa {
    /// Kernels spread over the past (offsets 0, −6, −12, …), unit-ish widths, small amplitudes.
    pub fn new(kernels: usize, heads: usize, device: &Device) -> Self {
        let fill = |f: &dyn Fn(usize, usize) -> f32| {
            let data: Vec<f32> =
                (0..kernels).flat_map(|s| (0..heads).map(move |h| (s, h))).map(|(s, h)| f(s, h)).collect();
            Param::from_tensor(Tensor::from_data(TensorData::new(data, [kernels, heads]), device))
        };
        Self {
            amplitude: fill(&|s, h| 0.1 * if (s + h) % 2 == 0 { 1.0 } else { -1.0 }),
            sharpness: fill(&|s, h| 0.02 * (1 + (s + h) % 3) as f32),
            offset: fill(&|s, _| -6.0 * s as f32),
        }
    }

    /// f(k) for k = −(T−1)..=T−1: [h, 2T−1].
    pub fn profile(&self, t: usize) -> Tensor<2> {
        self.evaluate((0..2 * t - 1).map(|i| i as f32 - (t as f32 - 1.0)).collect())
    }

    /// f(k) at the given offsets: [h, offsets].
    fn evaluate(&self, ks: Vec<f32>) -> Tensor<2> {
        let device = self.amplitude.device();
        let n = ks.len();
        let k = Tensor::<1>::from_data(TensorData::new(ks, [n]), &device).reshape([1, 1, n]);
        let a = self.amplitude.val().unsqueeze_dim::<3>(2);
        let b = self.sharpness.val().abs().unsqueeze_dim::<3>(2);
        let c = self.offset.val().unsqueeze_dim::<3>(2);
        let d = k - c;
        (a * (b.neg() * d.clone() * d).exp()).sum_dim(0).squeeze_dim::<2>(0)
    }

    /// f(−d) for d = 0..context (a key d frames before its query): [h, context].
    pub fn past(&self, context: usize) -> Tensor<2> {
        self.evaluate((0..context).map(|d| -(d as f32)).collect())
    }

    /// The Toeplitz score matrix F[h, i, j] = f(j − i): [h, T, T].
    pub fn scores(&self, t: usize) -> Tensor<3> {
        let profile = self.profile(t);
        let heads = profile.dims()[0];
        let idx: Vec<i64> = (0..t).flat_map(|i| (0..t).map(move |j| (j + t - 1 - i) as i64)).collect();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [t * t]), &profile.device());
        profile.select(1, idx).reshape([heads, t, t])
    }

    /// Additive scores of an attention tile of `nq` queries against `nk` keys, the first key
    /// `offset` frames before the first query: f(j − i) where the key lies within the last
    /// `context` frames up to the query (itself included), [`MASKED`] elsewhere. [h, nq, nk];
    /// differentiable in the TISA parameters.
    pub fn band_bias(&self, nq: usize, nk: usize, offset: usize, context: usize) -> Tensor<3> {
        let context = context.max(1);
        let past = self.past(context);
        let heads = past.dims()[0];
        let device = past.device();
        let mut idx = Vec::with_capacity(nq * nk);
        let mut mask = Vec::with_capacity(nq * nk);
        for i in 0..nq {
            for j in 0..nk {
                let d = (offset + i) as i64 - j as i64;
                let seen = d >= 0 && d < context as i64;
                idx.push(if seen { d } else { 0 });
                mask.push(if seen { 0.0 } else { MASKED });
            }
        }
        let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [nq * nk]), &device);
        let mask = Tensor::<1>::from_data(TensorData::new(mask, [nq * nk]), &device).reshape([1, nq, nk]);
        past.select(1, idx).reshape([heads, nq, nk]) + mask
    }
}
