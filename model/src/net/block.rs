//! AdaLN transformer block with causal TISA self-attention, and the final AdaLN layer.

use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::softmax;

use crate::kernels::{gelu_tanh, silu};
use std::ops::Range;

use burn::tensor::{Device, Int, Tensor, TensorData};

use super::tisa::Tisa;

/// x·(1 + scale) + shift, per token.
pub fn modulate(x: Tensor<3>, shift: Tensor<3>, scale: Tensor<3>) -> Tensor<3> {
    x.clone() * scale + x + shift
}

/// LayerNorm epsilon of the blocks and the final layer ([`plain_layer_norm`]; the CPU path's
/// LayerNorm uses it too).
pub(crate) const LN_EPS: f32 = 1e-6;

/// LayerNorm without affine parameters (eps 1e-6), as in DiT.
pub fn plain_layer_norm(dim: usize, device: &Device) -> LayerNorm {
    LayerNormConfig::new(dim).with_epsilon(f64::from(LN_EPS)).with_bias(false).init(device).no_grad_gamma()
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

/// Query frames per attention tile. Tiles sit on a fixed grid of absolute frames and each
/// tile attends to the same key span whatever range of frames is being computed (keys not
/// yet computed are zero and masked), so every attention product has the same shape, and so
/// the same rounding, in a streamed chunk as in the whole line.
pub const ATTENTION_TILE: usize = 16;

/// Steady-state tiles batched into one product at most, bounding the memory of a long line.
const TILES_PER_BATCH: usize = 64;

/// Keys and values of one block at one denoising step, for frames [start, start + len):
/// [B, h, len, d_h] each. Streaming keeps one per (step, block) so that later chunks attend to
/// earlier frames without recomputing them; it holds at most the attention context.
#[derive(Debug, Default)]
pub struct KvCache {
    start: usize,
    kv: Option<(Tensor<4>, Tensor<4>)>,
}

impl KvCache {
    /// One past the last cached frame.
    pub fn end(&self) -> usize {
        self.start + self.kv.as_ref().map_or(0, |(k, _)| k.dims()[2])
    }

    /// Frames held.
    pub fn len(&self) -> usize {
        self.end() - self.start
    }

    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.kv.is_none()
    }

    /// Adds keys and values of frames from `at` on; returns everything held.
    fn append(&mut self, at: usize, k: Tensor<4>, v: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let kv = match self.kv.take() {
            Some((k0, v0)) if self.start + k0.dims()[2] == at => {
                (Tensor::cat(vec![k0, k], 2), Tensor::cat(vec![v0, v], 2))
            }
            // A gap (or a restart) leaves nothing earlier worth keeping.
            _ => {
                self.start = at;
                (k, v)
            }
        };
        self.kv = Some(kv.clone());
        kv
    }

    /// Drops frames before `keep_from`.
    fn trim(&mut self, keep_from: usize) {
        let end = self.end();
        if keep_from <= self.start {
            return;
        }
        self.kv = self.kv.take().and_then(|(k, v)| {
            let keep = end.saturating_sub(keep_from);
            (keep > 0).then(|| (k.narrow(2, end - self.start - keep, keep), v.narrow(2, end - self.start - keep, keep)))
        });
        self.start = keep_from.min(end);
    }
}

/// One AdaLN block: per-token shift/scale/gate from the condition around causal attention and
/// an MLP.
#[derive(Module, Debug)]
pub struct AdaLnBlock {
    pub(super) norm: LayerNorm,
    pub(super) modulation: Linear,
    pub(super) qkv: Linear,
    pub(super) out: Linear,
    pub(super) tisa: Tisa,
    pub(super) fc1: Linear,
    pub(super) fc2: Linear,
    heads: usize,
}

impl AdaLnBlock {
    /// Width `hidden`, `heads` heads, MLP `hidden × mlp_ratio`.
    pub fn new(
        hidden: usize,
        heads: usize,
        mlp_ratio: f64,
        tisa_kernels: usize,
        zero_init: bool,
        device: &Device,
    ) -> Self {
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

    /// Attention heads.
    pub fn heads(&self) -> usize {
        self.heads
    }

    /// `x`, `c`: [B, n, H] with n ≥ `frames.len()` (rows past the range are padding and
    /// only shape the products) → [B, n, H]. Attention is causal over the last `context`
    /// frames (the query's own included): keys of earlier frames come from `cache`, which
    /// this call extends with the range's own keys and then trims to what later frames can
    /// still see. `bias(nq, nk, offset)` gives the additive scores of a tile of nq queries
    /// against nk keys whose first key lies `offset` frames before the first query
    /// ([`Tisa::band_bias`] or a cache of it).
    pub fn forward(
        &self,
        x: Tensor<3>,
        c: Tensor<3>,
        frames: Range<usize>,
        context: usize,
        cache: &mut KvCache,
        bias: &mut dyn FnMut(usize, usize, usize) -> Tensor<3>,
    ) -> Tensor<3> {
        let m = self.modulation.forward(silu(c));
        let [shift1, scale1, gate1, shift2, scale2, gate2] = split_last::<6>(&m);
        let h = self.attention(modulate(self.norm.forward(x.clone()), shift1, scale1), frames, context, cache, bias);
        let x = x + gate1 * h;
        let h = self.fc2.forward(gelu_tanh(self.fc1.forward(modulate(self.norm.forward(x.clone()), shift2, scale2))));
        x + gate2 * h
    }

    /// Causal multi-head attention with TISA scores over a sliding context, on the fixed tile
    /// grid of [`ATTENTION_TILE`]; [B, n, H] → [B, n, H] (rows past `frames` are zero).
    pub fn attention(
        &self,
        x: Tensor<3>,
        frames: Range<usize>,
        context: usize,
        cache: &mut KvCache,
        bias: &mut dyn FnMut(usize, usize, usize) -> Tensor<3>,
    ) -> Tensor<3> {
        const Q: usize = ATTENTION_TILE;
        let [b, rows, d] = x.dims();
        let (h, n) = (self.heads, frames.len());
        let dh = d / h;
        let context = context.max(1);
        let device = x.device();
        if n == 0 {
            return Tensor::zeros([b, rows, d], &device);
        }
        let qkv = self.qkv.forward(x).narrow(1, 0, n).reshape([b, n, 3, h, dh]).permute([2, 0, 3, 1, 4]); // [3, B, h, n, dh]
        let q = qkv.clone().narrow(0, 0, 1).squeeze_dim::<4>(0);
        let k = qkv.clone().narrow(0, 1, 1).squeeze_dim::<4>(0);
        let v = qkv.narrow(0, 2, 1).squeeze_dim::<4>(0);
        let (keys, values) = cache.append(frames.start, k, v);
        let c0 = cache.start;
        // The tiles covering the range, and the keys they read: [span_start, a1), zero past
        // the range (those keys are in every valid query's future, so masked).
        let (a0, a1) = ((frames.start / Q) * Q, frames.end.div_ceil(Q) * Q);
        let span_start = (a0 + 1).saturating_sub(context).max(c0);
        let pad_keys =
            |t: Tensor<4>| t.narrow(2, span_start - c0, frames.end - span_start).pad((0, 0, 0, a1 - frames.end), 0.0);
        let (keys, values) = (pad_keys(keys), pad_keys(values));
        let q = q.pad((0, 0, frames.start - a0, a1 - frames.end), 0.0); // [B, h, a1 − a0, dh]
        let scale = 1.0 / (dh as f64).sqrt();
        let mut outs = Vec::new();
        let mut tile = a0;
        while tile < a1 {
            let first_key = (tile + 1).saturating_sub(context);
            if tile + 1 < context {
                // Near the line's start a tile's keys begin at frame 0: a shorter span.
                let nk = tile + Q - first_key;
                let qt = q.clone().narrow(2, tile - a0, Q);
                let kt = keys.clone().narrow(2, first_key - span_start, nk);
                let vt = values.clone().narrow(2, first_key - span_start, nk);
                let logits =
                    qt.matmul(kt.swap_dims(2, 3)) * scale + bias(Q, nk, tile - first_key).unsqueeze_dim::<4>(0);
                outs.push(softmax(logits, 3).matmul(vt));
                tile += Q;
                continue;
            }
            // Steady tiles all read Q + context − 1 keys: batch them in one product.
            let count = ((a1 - tile) / Q).min(TILES_PER_BATCH);
            let nk = Q + context - 1;
            let idx: Vec<i64> = (0..count)
                .flat_map(|j| (0..nk).map(move |i| (tile + j * Q + 1 - context + i - span_start) as i64))
                .collect();
            let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [count * nk]), &device);
            let gather = |t: &Tensor<4>| t.clone().select(2, idx.clone()).reshape([b, h, count, nk, dh]);
            let (kt, vt) = (gather(&keys), gather(&values));
            let qt = q.clone().narrow(2, tile - a0, count * Q).reshape([b, h, count, Q, dh]);
            let logits = qt.matmul(kt.swap_dims(3, 4)) * scale
                + bias(Q, nk, context - 1).unsqueeze_dim::<4>(1).unsqueeze_dim::<5>(0);
            outs.push(softmax(logits, 4).matmul(vt).reshape([b, h, count * Q, dh]));
            tile += count * Q;
        }
        let y = if outs.len() == 1 { outs.remove(0) } else { Tensor::cat(outs, 2) };
        let y = y.narrow(2, frames.start - a0, n);
        // The next range starts at frames.end; its first tile reads keys from
        // tile_start + 1 − context on.
        cache.trim(((frames.end / Q) * Q + 1).saturating_sub(context));
        let y = y.swap_dims(1, 2).reshape([b, n, d]);
        // Padding rows keep the projection's row count ≥ 2, where its rounding is per row.
        self.out.forward(if rows > n { y.pad((0, 0, 0, rows - n), 0.0) } else { y })
    }
}

/// Final AdaLN layer: per-token shift/scale from the condition, then the k=1 decoder.
#[derive(Module, Debug)]
pub struct FinalLayer {
    pub(super) norm: LayerNorm,
    pub(super) modulation: Linear,
    pub(super) decoder: Linear,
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
