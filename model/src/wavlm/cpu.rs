//! WavLM's forward pass on the CPU kernels: the computation of [`WavLm::forward_backend`] on
//! plain frame-major buffers ([T][C]) and weights packed once, at load.
//!
//! Why: on burn's operations WavLM-Base took 4.6–5.1 s for 10 s of audio here, and every
//! released checkpoint conditions on WavLM-Large. Here a pass is packed products and single
//! row passes:
//!
//! - each feature-encoder conv is one product over its unfolded taps. Frame-major, the taps of
//!   output frame t are the input rows s·t .. s·t + k side by side, so a conv whose kernel is
//!   its stride (the last two) reads its input in place and the others (and the positional
//!   conv) copy overlapping rows in blocks of at least 1 MiB;
//! - the grouped positional conv (k = 128) is one such product per group, over a zero-padded
//!   group-major copy of the features;
//! - q, k and v are one product; each head's attention runs in query tiles against keys and
//!   values packed once per head, with the gated relative bias added to the scores in the
//!   softmax pass (the bias depends on j − i only: one row of 2T − 1 values a head);
//! - the exact GELU is the products' epilogue where no norm follows.
//!
//! Results differ from the backend path by rounding (summation order, the polynomial e^x and
//! erf): within 1e-5 of each tensor's scale (tests), and within the HF fixtures' 1e-4.

use std::sync::OnceLock;

use burn::nn::PaddingConfig1d;
use rayon::prelude::*;

use super::{FeatExtractNorm, WavLm, WavLmLayer, relative_bucket};
use crate::gemm::{Epilogue, PackedLinear, host_values as values};
use crate::kernels::{Pass, exp_fast, gelu_erf_scalar, lane_max, lane_sum, wide};

/// Queries per attention tile.
const QUERY_TILE: usize = 64;
/// Multiply-adds of a head's attention (scores and values) above which the heads run on
/// rayon's threads: 46 tokens (about 1 s) and more at d_h = 64.
const PARALLEL_ATTENTION_MACS: usize = 1 << 18;
/// Values a conv unfolds at a time (its overlapping taps copied into one block of 1 MiB, at
/// least 256 frames), so that each block's product is large enough to be split across threads
/// (the first conv's 10-tap rows in blocks of 256 frames ran on one thread).
const CONV_BLOCK_VALUES: usize = 1 << 18;
/// Row chunks of the GroupNorm's statistics: a fixed count, so that its sums (and so its
/// bits) do not depend on the number of threads.
const NORM_CHUNKS: usize = 8;

/// A norm's affine and epsilon.
struct Norm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
    eps: f32,
}

impl Norm {
    fn layer(norm: &burn::nn::LayerNorm, eps: f64) -> Option<Self> {
        let gamma = values(norm.gamma.val())?;
        let beta = match &norm.beta {
            Some(b) => values(b.val())?,
            None => vec![0.0; gamma.len()],
        };
        Some(Self { gamma, beta, eps: eps as f32 })
    }

    /// One group a channel only (Base's), else `None`.
    fn group(norm: &burn::nn::GroupNorm, channels: usize) -> Option<Self> {
        if norm.num_groups != channels || norm.num_channels != channels {
            return None;
        }
        let eps = norm.epsilon;
        let gamma = match &norm.gamma {
            Some(g) => values(g.val())?,
            None => vec![1.0; channels],
        };
        let beta = match &norm.beta {
            Some(b) => values(b.val())?,
            None => vec![0.0; channels],
        };
        Some(Self { gamma, beta, eps: eps as f32 })
    }

    /// LayerNorm of every row of `x` ([rows][C]) in place, then GELU when `gelu`.
    fn rows(&self, x: &mut [f32], gelu: bool) {
        wide(NormRows { norm: self, x, gelu });
    }
}

/// How a feature-encoder conv is normalised.
enum ConvNorm {
    /// GELU only (its product's epilogue).
    None,
    /// Base's conv 0: each channel over time (one group a channel), then GELU.
    Group(Norm),
    /// Large: each frame over channels, then GELU.
    Layer(Norm),
}

struct CpuConv {
    /// [k·C_in, C_out], tap-major.
    weight: PackedLinear,
    kernel: usize,
    stride: usize,
    norm: ConvNorm,
}

struct CpuLayer {
    /// q, k and v side by side: [D, 3D].
    qkv: PackedLinear,
    out: PackedLinear,
    /// The two gate rows of `gru_rel_pos_linear` (one map every head's slice goes through)
    /// summed over their 4 outputs: [2][d_h] (the sum of four linear maps is one), with their
    /// biases [2].
    gate_weight: Vec<f32>,
    gate_bias: [f32; 2],
    /// `gru_rel_pos_const`, [head].
    gate_const: Vec<f32>,
    norm: Norm,
    ffn_in: PackedLinear,
    ffn_out: PackedLinear,
    final_norm: Norm,
}

/// A [`WavLm`] packed for the CPU path.
pub(super) struct CpuWavLm {
    convs: Vec<CpuConv>,
    feature_norm: Norm,
    projection: PackedLinear,
    /// Per group, [k·C_g, C_g] with its bias and GELU.
    pos: Vec<PackedLinear>,
    pos_kernel: usize,
    encoder_norm: Norm,
    /// `rel_attn_embed`, [bucket][head].
    rel_embed: Vec<f32>,
    /// Each layer packed on first use: a released checkpoint reads WavLM-Large's layer 12 of
    /// 24, so half of its layers are never packed (0.6 GB not held).
    layers: Vec<OnceLock<Option<CpuLayer>>>,
    eps: f64,
    hidden: usize,
    heads: usize,
    stable: bool,
    buckets: (usize, usize),
}

impl std::fmt::Debug for CpuWavLm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CpuWavLm").field("hidden", &self.hidden).field("layers", &self.layers.len()).finish()
    }
}

/// What [`CpuWavLm::run`] returns, item-major ([B][T'][·]).
pub(super) struct CpuPass {
    pub(super) tokens: usize,
    pub(super) conv_features: Vec<f32>,
    pub(super) extract_features: Vec<f32>,
    pub(super) projected_features: Vec<f32>,
    pub(super) pos_conv_embedding: Vec<f32>,
    /// Index 0 (the encoder input) to the last layer run; only the last when not `keep`.
    pub(super) hidden_states: Vec<Vec<f32>>,
    /// The last layer's output with the final LayerNorm of the pre-LN encoder.
    pub(super) last_hidden_state: Option<Vec<f32>>,
}

impl CpuWavLm {
    /// `None` where a weight cannot be read back or a layer is not of the shapes this path
    /// covers.
    pub(super) fn new(m: &WavLm) -> Option<Self> {
        let cfg = &m.config;
        let eps = cfg.layer_norm_eps;
        let mut convs = Vec::new();
        for (i, conv) in m.conv_layers.iter().enumerate() {
            let [c_out, _, k] = conv.weight.dims();
            if conv.dilation != 1 || !matches!(conv.padding, PaddingConfig1d::Valid | PaddingConfig1d::Explicit(0, 0)) {
                return None;
            }
            let norm = match cfg.feat_extract_norm {
                FeatExtractNorm::Layer => ConvNorm::Layer(Norm::layer(m.conv_layer_norms.get(i)?, eps)?),
                FeatExtractNorm::Group if i == 0 => ConvNorm::Group(Norm::group(m.conv_group_norm.as_ref()?, c_out)?),
                FeatExtractNorm::Group => ConvNorm::None,
            };
            let weight = PackedLinear::from_conv1d(conv)?;
            let weight = if matches!(norm, ConvNorm::None) { weight.with_epilogue(Epilogue::GeluErf) } else { weight };
            convs.push(CpuConv { weight, kernel: k, stride: *cfg.conv_stride.get(i)?, norm });
        }
        let d = cfg.hidden_size;
        let groups = m.pos_conv.groups;
        let [_, cg, pk] = m.pos_conv.weight.dims();
        if groups * cg != d || m.pos_conv.dilation != 1 || m.pos_conv.stride != 1 {
            return None;
        }
        let pw = values(m.pos_conv.weight.val())?;
        let pb = match &m.pos_conv.bias {
            Some(b) => values(b.val())?,
            None => vec![0.0; d],
        };
        let pos = (0..groups)
            .map(|g| {
                // Row j·C_g + c is tap j of the group's input channel c; column o its output o.
                let unfolded: Vec<f32> = (0..pk * cg)
                    .flat_map(|jc| (0..cg).map(move |o| (jc / cg, jc % cg, o)))
                    .map(|(j, c, o)| pw[((g * cg + o) * cg + c) * pk + j])
                    .collect();
                PackedLinear::new(&unfolded, pk * cg, cg, Some(&pb[g * cg..(g + 1) * cg]))
                    .map(|p| p.with_epilogue(Epilogue::GeluErf))
            })
            .collect::<Option<Vec<_>>>()?;
        let heads = cfg.num_attention_heads;
        Some(Self {
            convs,
            feature_norm: Norm::layer(&m.feature_layer_norm, eps)?,
            projection: PackedLinear::from_linear(&m.feature_projection)?,
            pos,
            pos_kernel: pk,
            encoder_norm: Norm::layer(&m.encoder_layer_norm, eps)?,
            rel_embed: values(m.rel_attn_embed.val())?,
            layers: m.layers.iter().map(|_| OnceLock::new()).collect(),
            eps,
            hidden: d,
            heads,
            stable: cfg.do_stable_layer_norm,
            buckets: (cfg.num_buckets, cfg.max_bucket_distance),
        })
    }

    /// The pass over `wave` ([B][L] at 16 kHz) up to layer `max_layer` (1-based, at most the
    /// layer count). With `keep`, every intermediate is returned; without, only the last
    /// hidden state. `None` when the input does not fit (fewer samples than the receptive
    /// field, or a length that is not B whole items).
    /// `m` is the model this was packed from (its layers are packed from it on first use).
    pub(super) fn run(&self, m: &WavLm, wave: &[f32], batch: usize, max_layer: usize, keep: bool) -> Option<CpuPass> {
        if batch == 0 || !wave.len().is_multiple_of(batch) || max_layer > self.layers.len() {
            return None;
        }
        let len = wave.len() / batch;
        let mut pass = CpuPass {
            tokens: 0,
            conv_features: Vec::new(),
            extract_features: Vec::new(),
            projected_features: Vec::new(),
            pos_conv_embedding: Vec::new(),
            hidden_states: Vec::new(),
            last_hidden_state: None,
        };
        for item in wave.chunks_exact(len) {
            self.run_item(m, item, max_layer, keep, &mut pass)?;
        }
        Some(pass)
    }

    fn run_item(&self, m: &WavLm, wave: &[f32], max_layer: usize, keep: bool, pass: &mut CpuPass) -> Option<()> {
        let (mut x, mut c, mut t) = (wave.to_vec(), 1, wave.len());
        for conv in &self.convs {
            let (k, s, n) = (conv.kernel, conv.stride, conv.weight.n());
            if t < k {
                return None;
            }
            let t_out = (t - k) / s + 1;
            let mut y = unfold_product(&x, c, k, s, t_out, &conv.weight);
            match &conv.norm {
                ConvNorm::None => {}
                ConvNorm::Group(norm) => group_norm_gelu(&mut y, n, norm),
                ConvNorm::Layer(norm) => norm.rows(&mut y, true),
            }
            (x, c, t) = (y, n, t_out);
        }
        pass.tokens = t;
        let d = self.hidden;
        let mut extract = x.clone();
        self.feature_norm.rows(&mut extract, false);
        let mut projected = vec![0.0; t * d];
        self.projection.forward(&extract, &mut projected);
        let pos = self.pos_embedding(&projected, t);
        let mut h: Vec<f32> = projected.iter().zip(&pos).map(|(a, b)| a + b).collect();
        if !self.stable {
            self.encoder_norm.rows(&mut h, false);
        }
        let bias = self.relative_bias(t);
        if keep {
            pass.conv_features.extend_from_slice(&x);
            pass.extract_features.extend_from_slice(&extract);
            pass.projected_features.extend_from_slice(&projected);
            pass.pos_conv_embedding.extend_from_slice(&pos);
            append(&mut pass.hidden_states, 0, &h);
        }
        for (l, (packed, layer)) in self.layers[..max_layer].iter().zip(&m.layers).enumerate() {
            let layer = packed.get_or_init(|| CpuLayer::new(layer, self.hidden, self.heads, self.eps)).as_ref()?;
            h = self.layer(layer, h, t, &bias)?;
            if keep {
                append(&mut pass.hidden_states, l + 1, &h);
            }
        }
        if !keep {
            // The one state kept, item after item.
            append(&mut pass.hidden_states, 0, &h);
        }
        if max_layer == self.layers.len() {
            if self.stable {
                self.encoder_norm.rows(&mut h, false);
            }
            pass.last_hidden_state.get_or_insert_with(Vec::new).extend_from_slice(&h);
        }
        Some(())
    }

    /// The positional conv's GELU output for features `x` ([T][D]): per group, over a copy of
    /// its channels padded with k/2 zero frames each side. The even kernel gives T + 1 frames;
    /// the last is dropped (as HF does), so only T are computed.
    fn pos_embedding(&self, x: &[f32], t: usize) -> Vec<f32> {
        let (d, k) = (self.hidden, self.pos_kernel);
        let cg = d / self.pos.len();
        let half = k / 2;
        let embed = |g: usize, weight: &PackedLinear| {
            let mut padded = vec![0.0; (t + k) * cg];
            for (r, row) in x.chunks_exact(d).enumerate() {
                padded[(r + half) * cg..(r + half + 1) * cg].copy_from_slice(&row[g * cg..(g + 1) * cg]);
            }
            unfold_product(&padded, cg, k, 1, t, weight)
        };
        // The groups' products are narrow (C_g = 48 columns at Base): they run side by side.
        let groups: Vec<Vec<f32>> = self.pos.par_iter().enumerate().map(|(g, w)| embed(g, w)).collect();
        let mut out = vec![0.0; t * d];
        for (g, y) in groups.iter().enumerate() {
            for (o, yr) in out.chunks_exact_mut(d).zip(y.chunks_exact(cg)) {
                o[g * cg..(g + 1) * cg].copy_from_slice(yr);
            }
        }
        out
    }

    /// Layer 0's bias as a function of j − i: [head][2T − 1], entry j − i + T − 1.
    pub(super) fn relative_bias(&self, t: usize) -> Vec<f32> {
        let (nb, md) = self.buckets;
        let heads = self.heads;
        let span = 2 * t - 1;
        let mut bias = vec![0.0; heads * span];
        for r in 0..span {
            let b = relative_bucket(r as i64 - (t as i64 - 1), nb, md);
            for h in 0..heads {
                bias[h * span + r] = self.rel_embed[b * heads + h];
            }
        }
        bias
    }

    /// One encoder layer on `x` ([T][D]): pre-LN (Large) or post-LN (Base).
    fn layer(&self, layer: &CpuLayer, mut x: Vec<f32>, t: usize, bias: &[f32]) -> Option<Vec<f32>> {
        if self.stable {
            let mut h = x.clone();
            layer.norm.rows(&mut h, false);
            let a = self.attention(layer, &h, t, bias)?;
            x.iter_mut().zip(&a).for_each(|(v, a)| *v += a);
            let mut f = x.clone();
            layer.final_norm.rows(&mut f, false);
            let f = self.ffn(layer, &f, t);
            x.iter_mut().zip(&f).for_each(|(v, f)| *v += f);
        } else {
            let a = self.attention(layer, &x, t, bias)?;
            x.iter_mut().zip(&a).for_each(|(v, a)| *v += a);
            layer.norm.rows(&mut x, false);
            let f = self.ffn(layer, &x, t);
            x.iter_mut().zip(&f).for_each(|(v, f)| *v += f);
            layer.final_norm.rows(&mut x, false);
        }
        Some(x)
    }

    fn ffn(&self, layer: &CpuLayer, x: &[f32], t: usize) -> Vec<f32> {
        let mut mid = vec![0.0; t * layer.ffn_in.n()];
        layer.ffn_in.forward(x, &mut mid);
        let mut y = vec![0.0; t * self.hidden];
        layer.ffn_out.forward(&mid, &mut y);
        y
    }

    /// Multi-head attention with the gated relative bias: `x` [T][D] → [T][D].
    fn attention(&self, layer: &CpuLayer, x: &[f32], t: usize, bias: &[f32]) -> Option<Vec<f32>> {
        let (d, heads) = (self.hidden, self.heads);
        let dh = d / heads;
        let mut qkv = vec![0.0; t * 3 * d];
        layer.qkv.forward(x, &mut qkv);
        let run = |&head: &usize| self.attention_head(layer, x, &qkv, t, head, &bias[head * (2 * t - 1)..]);
        let all: Vec<usize> = (0..heads).collect();
        let outs: Vec<Vec<f32>> = if heads > 1 && 2 * t * t * dh >= PARALLEL_ATTENTION_MACS {
            all.par_iter().map(run).collect::<Option<_>>()
        } else {
            all.iter().map(run).collect()
        }?;
        let mut y = vec![0.0; t * d];
        for (head, o) in outs.iter().enumerate() {
            for (r, or) in o.chunks_exact(dh).enumerate() {
                y[r * d + head * dh..r * d + (head + 1) * dh].copy_from_slice(or);
            }
        }
        let mut out = vec![0.0; t * d];
        layer.out.forward(&y, &mut out);
        Some(out)
    }

    /// One head's output, [T][d_h]: softmax over all keys of q_i·k_j/√d_h + gate_i·bias(j − i),
    /// gate_i from the layer's input row i (a, b = σ of the two summed gate rows;
    /// gate = a·(b·c − 1) + 2).
    fn attention_head(
        &self,
        layer: &CpuLayer,
        x: &[f32],
        qkv: &[f32],
        t: usize,
        head: usize,
        bias: &[f32],
    ) -> Option<Vec<f32>> {
        let d = self.hidden;
        let dh = d / self.heads;
        let scale = (1.0 / (dh as f64).sqrt()) as f32;
        let row = |j: usize| &qkv[j * 3 * d..(j + 1) * 3 * d];
        let keys = PackedLinear::from_columns(dh, t, |j| &row(j)[d + head * dh..])?;
        let vals = PackedLinear::from_rows(t, dh, |j| &row(j)[2 * d + head * dh..])?;
        let (wa, wb) = layer.gate_weight.split_at(dh);
        let ([ba, bb], cst) = (layer.gate_bias, layer.gate_const[head]);
        let sigmoid = |z: f32| 1.0 / (1.0 + exp_fast(-z));
        let gates: Vec<f32> = x
            .chunks_exact(d)
            .map(|xr| {
                let xh = &xr[head * dh..(head + 1) * dh];
                let a = sigmoid(xh.iter().zip(wa).map(|(x, w)| x * w).sum::<f32>() + ba);
                let b = sigmoid(xh.iter().zip(wb).map(|(x, w)| x * w).sum::<f32>() + bb);
                a * (b * cst - 1.0) + 2.0
            })
            .collect();
        let mut y = vec![0.0; t * dh];
        let (mut q, mut scores) = (Vec::new(), Vec::new());
        for i0 in (0..t).step_by(QUERY_TILE) {
            let i1 = (i0 + QUERY_TILE).min(t);
            q.clear();
            for i in i0..i1 {
                q.extend(row(i)[head * dh..(head + 1) * dh].iter().map(|v| v * scale));
            }
            scores.resize((i1 - i0) * t, 0.0);
            keys.forward(&q, &mut scores);
            wide(BiasedSoftmax { scores: &mut scores, bias, gates: &gates[i0..i1], i0, t });
            vals.forward(&scores, &mut y[i0 * dh..i1 * dh]);
        }
        Some(y)
    }
}

impl CpuLayer {
    fn new(l: &WavLmLayer, d: usize, heads: usize, eps: f64) -> Option<Self> {
        let dh = d / heads;
        let weight = |lin: &burn::nn::Linear| values(lin.weight.val());
        let bias = |lin: &burn::nn::Linear| match &lin.bias {
            Some(b) => values(b.val()),
            None => Some(vec![0.0; lin.weight.dims()[1]]),
        };
        let (wq, wk, wv) = (weight(&l.q_proj)?, weight(&l.k_proj)?, weight(&l.v_proj)?);
        let mut w = Vec::with_capacity(d * 3 * d);
        for r in 0..d {
            for m in [&wq, &wk, &wv] {
                w.extend_from_slice(m.get(r * d..(r + 1) * d)?);
            }
        }
        let b: Vec<f32> = [bias(&l.q_proj)?, bias(&l.k_proj)?, bias(&l.v_proj)?].concat();
        let qkv = PackedLinear::new(&w, d, 3 * d, Some(&b))?;
        // gru_rel_pos_linear: [d_h, 8]; outputs 0..4 sum to gate a's logit, 4..8 to b's.
        let gw = weight(&l.gru_rel_pos_linear)?;
        let gb = bias(&l.gru_rel_pos_linear)?;
        if gw.len() != dh * 8 || gb.len() != 8 {
            return None;
        }
        let summed = |r: usize, half: usize| (0..4).map(|o| gw[r * 8 + half * 4 + o]).sum::<f32>();
        let gate_weight = (0..2).flat_map(|half| (0..dh).map(move |r| (r, half))).map(|(r, h)| summed(r, h)).collect();
        Some(Self {
            qkv,
            out: PackedLinear::from_linear(&l.out_proj)?,
            gate_weight,
            gate_bias: [gb[..4].iter().sum::<f32>(), gb[4..].iter().sum::<f32>()],
            gate_const: values(l.gru_rel_pos_const.val())?,
            norm: Norm::layer(&l.layer_norm, eps)?,
            ffn_in: PackedLinear::from_linear(&l.ffn_in)?.with_epilogue(Epilogue::GeluErf),
            ffn_out: PackedLinear::from_linear(&l.ffn_out)?,
            final_norm: Norm::layer(&l.final_layer_norm, eps)?,
        })
    }
}

/// Appends `h` to state `index` of `states`, creating it for the first item.
fn append(states: &mut Vec<Vec<f32>>, index: usize, h: &[f32]) {
    if states.len() <= index {
        states.push(Vec::new());
    }
    states[index].extend_from_slice(h);
}

/// The conv `weight` (tap-major, [k·C, N]) over `x` ([frames][C]) with stride `s`, for
/// output frames 0..t_out: [t_out][N]. Frame t's taps are input rows s·t .. s·t + k, so with
/// k = s they are `x` itself; otherwise they are copied, [`CONV_BLOCK_VALUES`] at a time.
fn unfold_product(x: &[f32], c: usize, k: usize, s: usize, t_out: usize, weight: &PackedLinear) -> Vec<f32> {
    let (width, n) = (k * c, weight.n());
    let mut y = vec![0.0; t_out * n];
    if k == s {
        weight.forward(&x[..t_out * width], &mut y);
        return y;
    }
    let rows = (CONV_BLOCK_VALUES / width).max(256);
    let mut block = Vec::with_capacity(rows.min(t_out) * width);
    for (b, out) in y.chunks_mut(rows * n).enumerate() {
        block.clear();
        for r in b * rows..b * rows + out.len() / n {
            block.extend_from_slice(&x[s * r * c..s * r * c + width]);
        }
        weight.forward(&block, out);
    }
    y
}

/// Base's GroupNorm with one channel a group (each channel over all frames, biased variance;
/// Σx and Σx² in f64 over the ~32 000 frames of 10 s, in [`NORM_CHUNKS`] row chunks on rayon's
/// threads), its affine, then GELU: `y` [T][C].
fn group_norm_gelu(y: &mut [f32], c: usize, norm: &Norm) {
    let frames = y.len() / c;
    let chunk = frames.div_ceil(NORM_CHUNKS).max(1) * c;
    let partial: Vec<Vec<f64>> = y
        .par_chunks(chunk)
        .map(|rows| {
            let mut sums = vec![0.0f64; 2 * c];
            for row in rows.chunks_exact(c) {
                let (s1, s2) = sums.split_at_mut(c);
                for ((a, b), &v) in s1.iter_mut().zip(s2.iter_mut()).zip(row) {
                    let v = f64::from(v);
                    *a += v;
                    *b += v * v;
                }
            }
            sums
        })
        .collect();
    let mut sums = vec![0.0f64; 2 * c];
    for p in &partial {
        sums.iter_mut().zip(p).for_each(|(s, v)| *s += v);
    }
    let n = frames.max(1) as f64;
    let (mut scale, mut shift) = (Vec::with_capacity(c), Vec::with_capacity(c));
    for ch in 0..c {
        let mean = sums[ch] / n;
        let var = (sums[c + ch] / n - mean * mean).max(0.0);
        let s = f64::from(norm.gamma[ch]) / (var + f64::from(norm.eps)).sqrt();
        scale.push(s as f32);
        shift.push((f64::from(norm.beta[ch]) - mean * s) as f32);
    }
    y.par_chunks_mut(chunk).for_each(|rows| wide(AffineGelu { y: rows, scale: &scale, shift: &shift }));
}

/// `y[r][c] = gelu(y[r][c]·scale[c] + shift[c])`.
struct AffineGelu<'a> {
    y: &'a mut [f32],
    scale: &'a [f32],
    shift: &'a [f32],
}

impl Pass for AffineGelu<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let c = self.scale.len();
        for row in self.y.chunks_exact_mut(c) {
            for ((v, &s), &b) in row.iter_mut().zip(self.scale).zip(self.shift) {
                *v = gelu_erf_scalar(*v * s + b);
            }
        }
    }
}

/// LayerNorm of every row (mean, biased variance), its affine, then GELU when `gelu`.
struct NormRows<'a> {
    norm: &'a Norm,
    x: &'a mut [f32],
    gelu: bool,
}

impl Pass for NormRows<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let Self { norm, x, gelu } = self;
        let c = norm.gamma.len();
        for row in x.chunks_exact_mut(c) {
            let mean = lane_sum(row, |v| v) / c as f32;
            let var = lane_sum(row, |v| (v - mean) * (v - mean)) / c as f32;
            let inv = 1.0 / (var + norm.eps).sqrt();
            for ((v, &g), &b) in row.iter_mut().zip(&norm.gamma).zip(&norm.beta) {
                *v = (*v - mean) * inv * g + b;
            }
            if gelu {
                row.iter_mut().for_each(|v| *v = gelu_erf_scalar(*v));
            }
        }
    }
}

/// Scores of a query tile ([rows][T], queries i0..) → attention weights: query i's logits are
/// its scores plus gate_i · bias[j − i + T − 1], softmaxed over every key.
struct BiasedSoftmax<'a> {
    scores: &'a mut [f32],
    bias: &'a [f32],
    gates: &'a [f32],
    i0: usize,
    t: usize,
}

impl Pass for BiasedSoftmax<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let Self { scores, bias, gates, i0, t } = self;
        for (r, (s, &g)) in scores.chunks_exact_mut(t).zip(gates).enumerate() {
            let i = i0 + r;
            let b = &bias[t - 1 - i..2 * t - 1 - i];
            s.iter_mut().zip(b).for_each(|(v, &bv)| *v += g * bv);
            let max = lane_max(s);
            s.iter_mut().for_each(|v| *v = exp_fast(*v - max));
            let inv = 1.0 / lane_sum(s, |v| v);
            s.iter_mut().for_each(|v| *v *= inv);
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::tensor::{Device, Tensor, TensorData};

    use super::super::WavLmConfig;
    use super::*;

    #[test]
    fn the_relative_bias_row_is_layer_zeros_position_bias() {
        let device = Device::flex();
        let config = WavLmConfig {
            hidden_size: 64,
            num_attention_heads: 4,
            intermediate_size: 32,
            num_hidden_layers: 1,
            conv_dim: vec![16; 7],
            ..WavLmConfig::base()
        };
        let mut m = WavLm::zeros(config, &device).expect("model");
        let mut r = crate::noise::Xoshiro::new(3);
        let embed: Vec<f32> = (0..320 * 4).map(|_| r.normal() as f32).collect();
        m.rel_attn_embed = Param::from_tensor(Tensor::from_data(TensorData::new(embed, [320, 4]), &device));
        m.set_cpu_kernels(true);
        let cpu = m.cpu.as_ref().expect("packed");
        // Beyond 800 tokens the buckets saturate at both ends.
        for t in [1, 2, 65, 1000] {
            let want = values(m.position_bias(t)).expect("f32");
            let row = cpu.relative_bias(t);
            let span = 2 * t - 1;
            for h in 0..4 {
                for i in 0..t {
                    for j in 0..t {
                        let (w, g) = (want[(h * t + i) * t + j], row[h * span + j + t - 1 - i]);
                        assert!(w == g, "t {t}, head {h}, query {i}, key {j}: {g} vs {w}");
                    }
                }
            }
        }
    }
}
