//! The AdaLN blocks and the final layer for inference on the CPU, on plain buffers: weights
//! packed once per model ([`PackedLinear`]), every block's and the final layer's modulation in
//! one product per step (they all read silu(c)), LayerNorm, modulation, gates and residuals in
//! single passes, the MLP's GELU as fc1's epilogue, attention in query tiles against
//! per-(step, block) key/value caches (keys packed once per item and head, as frames arrive). On a long
//! step (40 frames and up) attention runs one task per (item, head) on rayon's threads: on one
//! of two cores it was 28–31 % of a 200-frame step.
//!
//! A streamed denoising step computes 8–40 frames, where the backend's per-operation cost
//! (some 300 tensor operations per step, each allocating) was most of the time. Here a step is
//! about a dozen products and a few passes over small buffers.
//!
//! Rounding: every value a frame gets depends on that frame's inputs and on the keys it
//! attends to, never on how many frames are computed together, so a streamed line gets bit for
//! bit what it gets in one go, with any thread count. The results differ from the backend path
//! ([`AdaLnBlock::forward`]) by summation order only (≈ 1e-6 relative; tests).

use std::ops::Range;

use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;

use super::PersonaGestorNet;
use super::block::LN_EPS;
use super::cpu_downsample::CpuDownsampler;
use crate::gemm::{Epilogue, PackedLinear, WeightPrecision, host_values as values};
use crate::kernels::{Pass, exp_fast, lane_max, lane_sum, silu_scalar, wide};

/// Queries per attention tile (a tile's scores and outputs are one product each).
const QUERY_TILE: usize = 16;

/// Multiply-adds (scores and outputs, all heads) above which a step's attention heads run on
/// rayon's threads: 40 frames of the demo network and up. Below, the hand-off costs about
/// what the work does; above, attention was a quarter of a 200-frame step on one of two cores.
const PARALLEL_ATTENTION_MACS: usize = 1 << 21;

/// One block's weights for the CPU path.
struct CpuBlock {
    gamma: Vec<f32>,
    qkv: PackedLinear,
    out: PackedLinear,
    fc1: PackedLinear,
    fc2: PackedLinear,
    /// f(−d) per head, oldest distance first: [heads][context] with d = context − 1 − index,
    /// so that a query's keys, in frame order, read it forwards.
    past: Vec<f32>,
}

/// The blocks and final layer of a [`PersonaGestorNet`], packed for the CPU path.
pub struct CpuNet {
    /// The gesture encoder Conv1d as a product over its unfolded taps: [k·D, H].
    encoder: PackedLinear,
    kernel: usize,
    hidden: usize,
    heads: usize,
    context: usize,
    channels: usize,
    blocks: Vec<CpuBlock>,
    /// Every block's [shift1, scale1, gate1, shift2, scale2, gate2] and the final layer's
    /// [shift, scale], side by side: [H, 6H·blocks + 2H].
    modulation: PackedLinear,
    final_gamma: Vec<f32>,
    decoder: PackedLinear,
    /// The audio condition's down-sampler (`None`: a conv this path does not cover; the
    /// backend computes z_l).
    downsampler: Option<CpuDownsampler>,
}

impl std::fmt::Debug for CpuNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CpuNet")
            .field("hidden", &self.hidden)
            .field("blocks", &self.blocks.len())
            .finish_non_exhaustive()
    }
}

impl CpuNet {
    /// Packs `net` for the CPU path; `None` off the CPU backend, under autodiff (training
    /// needs the graph), or if a weight cannot be read back.
    pub fn new(net: &PersonaGestorNet) -> Option<Self> {
        let device = net.encoder.weight.val().device();
        if device.is_autodiff() || device != Device::flex() {
            return None;
        }
        let cfg = net.config();
        let (hidden, context) = (cfg.hidden, cfg.context_frames.max(1));
        let mut mod_weights: Vec<Vec<f32>> = Vec::new();
        let mut mod_biases: Vec<f32> = Vec::new();
        let mut take_modulation = |l: &burn::nn::Linear| -> Option<()> {
            let [_, n] = l.weight.dims();
            mod_weights.push(values(l.weight.val())?);
            mod_biases.extend(match &l.bias {
                Some(b) => values(b.val())?,
                None => vec![0.0; n],
            });
            Some(())
        };
        let mut blocks = Vec::with_capacity(net.blocks.len());
        for blk in &net.blocks {
            take_modulation(&blk.modulation)?;
            blocks.push(CpuBlock {
                gamma: values(blk.norm.gamma.val())?,
                qkv: PackedLinear::from_linear(&blk.qkv)?,
                out: PackedLinear::from_linear(&blk.out)?,
                // The MLP's GELU as fc1 stores its outputs, not as a pass over them.
                fc1: PackedLinear::from_linear(&blk.fc1)?.with_epilogue(Epilogue::GeluTanh),
                fc2: PackedLinear::from_linear(&blk.fc2)?,
                past: values(blk.tisa.past(context))?
                    .chunks(context)
                    .flat_map(|head| head.iter().rev().copied())
                    .collect(),
            });
        }
        take_modulation(&net.final_layer.modulation)?;
        // Side by side: row kk of the joint weight is row kk of each part in turn.
        let widths: Vec<usize> = mod_weights.iter().map(|w| w.len() / hidden).collect();
        let total: usize = widths.iter().sum();
        let mut joint = Vec::with_capacity(hidden * total);
        for kk in 0..hidden {
            for (w, &n) in mod_weights.iter().zip(&widths) {
                joint.extend_from_slice(&w[kk * n..(kk + 1) * n]);
            }
        }
        let (d, k) = (cfg.motion_channels, net.encoder.kernel_size);
        if net.encoder.weight.dims() != [hidden, d, k] {
            return None;
        }
        Some(Self {
            encoder: PackedLinear::from_conv1d(&net.encoder)?,
            kernel: k,
            hidden,
            heads: cfg.heads,
            context,
            channels: cfg.motion_channels,
            blocks,
            modulation: PackedLinear::new(&joint, hidden, total, Some(&mod_biases))?,
            final_gamma: values(net.final_layer.norm.gamma.val())?,
            decoder: PackedLinear::from_linear(&net.final_layer.decoder)?,
            downsampler: CpuDownsampler::new(&net.downsampler),
        })
    }

    /// These weights in `precision`: every product a denoising step runs (encoder, qkv, out,
    /// MLP, modulation, decoder). The per-line down-sampler, biases and norms stay f32.
    pub fn with_precision(self, precision: WeightPrecision) -> Self {
        let to = |w: PackedLinear| w.to_precision(precision);
        Self {
            encoder: to(self.encoder),
            modulation: to(self.modulation),
            decoder: to(self.decoder),
            blocks: self
                .blocks
                .into_iter()
                .map(|b| CpuBlock { qkv: to(b.qkv), out: to(b.out), fc1: to(b.fc1), fc2: to(b.fc2), ..b })
                .collect(),
            ..self
        }
    }

    /// How the step's weights are held.
    pub fn precision(&self) -> WeightPrecision {
        self.decoder.precision()
    }

    /// The down-sampler on this path, if it covers the network's.
    pub(crate) fn downsampler(&self) -> Option<&CpuDownsampler> {
        self.downsampler.as_ref()
    }

    /// The gesture encoder for `frames`, reading x's frames `window` ([B, window length, D]),
    /// with replicate padding at each item's own ends (as [`PersonaGestorNet::encode`]):
    /// [B·n, H].
    fn encode(&self, x: &[f32], b: usize, lengths: &[usize], window: Range<usize>, frames: Range<usize>) -> Vec<f32> {
        let (d, k, n) = (self.channels, self.kernel, frames.len());
        let w = window.len();
        let reach = (k / 2) as i64;
        let mut taps = vec![0.0; b * n * k * d];
        for (item, &len) in lengths.iter().enumerate().take(b) {
            for r in 0..n {
                for j in 0..k {
                    let f = (frames.start as i64 + r as i64 + j as i64 - reach).clamp(0, len.max(1) as i64 - 1);
                    let at = (f - window.start as i64).clamp(0, w as i64 - 1) as usize;
                    let dst = ((item * n + r) * k + j) * d;
                    taps[dst..dst + d].copy_from_slice(&x[(item * w + at) * d..(item * w + at + 1) * d]);
                }
            }
        }
        let mut h = vec![0.0; b * n * self.hidden];
        self.encoder.forward(&taps, &mut h);
        h
    }

    /// ε̂ for `frames` of every item: `x` [B, window length, D] (frames `window` of x_t) and
    /// `c` (condition plus step embedding) [B·n, H] → [B, n, D] with n = `frames.len()`.
    /// `caches[block]` holds each block's keys and values of earlier frames at this step.
    // Internal hot path: the inputs, the caches and the scratch are all distinct borrows.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &self,
        x: &Tensor<3>,
        lengths: &[usize],
        window: Range<usize>,
        frames: Range<usize>,
        c: &[f32],
        caches: &mut Vec<CpuKv>,
        scratch: &mut CpuScratch,
    ) -> Option<Tensor<3>> {
        let device = x.device();
        let [b, w, d] = x.dims();
        let n = frames.len();
        if d != self.channels || c.len() != b * n * self.hidden || w != window.len() || lengths.len() != b {
            return None;
        }
        if n == 0 {
            // Nothing to compute, and the caches stay as they are.
            return Some(Tensor::zeros([b, 0, self.channels], &device));
        }
        let mut h = self.encode(&values(x.clone())?, b, lengths, window, frames.clone());
        let hd = self.hidden;
        let silu_c: Vec<f32> = wide(Silu(c));
        let width = self.modulation.n();
        let mlp = self.blocks.first().map_or(0, |blk| blk.fc1.n());
        let CpuScratch { mods, x, qkv, y, o, f } = scratch;
        // Products, passes and attention (every item's and head's rows) overwrite every value
        // they own, so stale values need no clearing.
        for (buf, len) in [
            (&mut *mods, b * n * width),
            (&mut *x, b * n * hd),
            (&mut *qkv, b * n * 3 * hd),
            (&mut *y, b * n * hd),
            (&mut *o, b * n * hd),
            (&mut *f, b * n * mlp),
        ] {
            buf.resize(len, 0.0);
        }
        let (mods, x, qkv, y, o, f) = (&mut mods[..], &mut x[..], &mut qkv[..], &mut y[..], &mut o[..], &mut f[..]);
        self.modulation.forward(&silu_c, mods);
        caches.resize_with(self.blocks.len(), CpuKv::default);
        for (j, (blk, cache)) in self.blocks.iter().zip(caches.iter_mut()).enumerate() {
            // Column of part s of this block's modulation in a row of `mods`.
            let part = |s: usize| (6 * j + s) * hd;
            // Attention.
            wide(NormModulate { h: &h, gamma: &blk.gamma, mods, width, shift: part(0), scale: part(1), x });
            blk.qkv.forward(x, qkv);
            cache.append(frames.start, qkv, b, n, hd, self.heads);
            self.attention(blk, cache, qkv, frames.clone(), b, y);
            cache.trim((frames.end + 1).saturating_sub(self.context));
            blk.out.forward(y, o);
            wide(GatedResidual { h: &mut h, o, mods, width, gate: part(2) });
            // MLP.
            wide(NormModulate { h: &h, gamma: &blk.gamma, mods, width, shift: part(3), scale: part(4), x });
            blk.fc1.forward(x, f);
            blk.fc2.forward(f, o);
            wide(GatedResidual { h: &mut h, o, mods, width, gate: part(5) });
        }
        let last = 6 * self.blocks.len() * hd;
        wide(NormModulate { h: &h, gamma: &self.final_gamma, mods, width, shift: last, scale: last + hd, x });
        let mut eps = vec![0.0; b * n * self.channels];
        self.decoder.forward(x, &mut eps);
        Some(Tensor::from_data(TensorData::new(eps, [b, n, self.channels]), &device))
    }

    /// Causal attention with TISA scores over the last `context` frames: `qkv` [B·n, 3H]
    /// (q, k, v side by side, heads within each) → `y` [B·n, H]. Each (item, head) is one
    /// task ([`attention_head`](Self::attention_head)); tasks run on rayon's threads when the
    /// step is long enough to repay the hand-off, and write their own rows, so the result
    /// does not depend on how they are scheduled.
    fn attention(&self, blk: &CpuBlock, cache: &CpuKv, qkv: &[f32], frames: Range<usize>, b: usize, y: &mut [f32]) {
        let (hd, heads, n) = (self.hidden, self.heads, frames.len());
        let dh = hd / heads;
        let tasks: Vec<(usize, usize)> = (0..b).flat_map(|item| (0..heads).map(move |head| (item, head))).collect();
        let keys = (n + self.context).min(frames.end.saturating_sub(cache.start));
        let run = |&(item, head): &(usize, usize)| self.attention_head(blk, cache, qkv, frames.clone(), item, head);
        let outs: Vec<Vec<f32>> = if tasks.len() > 1 && 2 * tasks.len() * n * keys * dh >= PARALLEL_ATTENTION_MACS {
            tasks.par_iter().map(run).collect()
        } else {
            tasks.iter().map(run).collect()
        };
        for (&(item, head), out) in tasks.iter().zip(&outs) {
            for (r, o) in out.chunks_exact(dh).enumerate() {
                let row = (item * n + r) * hd + head * dh;
                y[row..row + dh].copy_from_slice(o);
            }
        }
    }

    /// One item's and head's attention output, [n][H / heads]. Queries go in tiles of
    /// [`QUERY_TILE`], each tile's scores and output as two products against the keys its
    /// queries see. A query's scores are its own dot products; its softmax runs over its own
    /// keys in frame order, and keys outside them get weight exactly 0: so its output does not
    /// depend on the tile it falls in, nor on how the line is chunked.
    fn attention_head(
        &self,
        blk: &CpuBlock,
        cache: &CpuKv,
        qkv: &[f32],
        frames: Range<usize>,
        item: usize,
        head: usize,
    ) -> Vec<f32> {
        let (hd, heads, n) = (self.hidden, self.heads, frames.len());
        let dh = hd / heads;
        let scale = (1.0 / (dh as f64).sqrt()) as f32;
        let mut y = vec![0.0; n * dh];
        let (mut q, mut scores) = (Vec::new(), Vec::new());
        let Some(vals) = cache.values.get(item) else { return y };
        let at = |key: usize| (key - cache.start) * hd + head * dh;
        // Every key of the step, as columns, packed as they arrived: each tile reads its keys
        // as a range of panels.
        let held = cache.start..frames.end;
        let Some(kt) = cache.keys.get(item).and_then(|k| k.get(head)).filter(|kt| kt.n() == held.len() && kt.k() == dh)
        else {
            return y;
        };
        // A tile's values, packed over the same buffer every tile.
        let mut v = PackedLinear::empty();
        let past = &blk.past[head * self.context..(head + 1) * self.context];
        for tile in (0..n).step_by(QUERY_TILE) {
            let rows = QUERY_TILE.min(n - tile);
            let (i0, i1) = (frames.start + tile, frames.start + tile + rows);
            // From the panel that holds the tile's oldest key: keys before it (and after each
            // query) get weight exactly 0.
            let oldest = (i0 + 1).saturating_sub(self.context).max(cache.start);
            let span = oldest - (oldest - cache.start) % PackedLinear::PANEL..i1;
            if !v.refill_rows(span.len(), dh, |j| &vals[at(span.start + j)..]) {
                continue;
            }
            q.clear();
            for r in tile..tile + rows {
                let row = (item * n + r) * 3 * hd + head * dh;
                q.extend_from_slice(&qkv[row..row + dh]);
            }
            scores.resize(rows * span.len(), 0.0);
            if !kt.forward_columns(&q, span.start - cache.start..span.end - cache.start, &mut scores) {
                continue;
            }
            wide(SoftmaxRows {
                scores: &mut scores,
                span: span.clone(),
                i0,
                scale,
                past,
                oldest: cache.start,
                context: self.context,
            });
            v.forward(&scores, &mut y[tile * dh..(tile + rows) * dh]);
        }
        y
    }
}

/// SiLU of every value.
struct Silu<'a>(&'a [f32]);

impl Pass for Silu<'_> {
    type Output = Vec<f32>;

    #[inline(always)]
    fn run(self) -> Vec<f32> {
        self.0.iter().map(|&v| silu_scalar(v)).collect()
    }
}

/// `x[r] = LN(h[r])·γ·(1 + scale_r) + shift_r` for every row, shift_r and scale_r the H values
/// from columns `shift` and `scale` of row r of `mods` ([rows, width]).
struct NormModulate<'a> {
    h: &'a [f32],
    gamma: &'a [f32],
    mods: &'a [f32],
    width: usize,
    shift: usize,
    scale: usize,
    x: &'a mut [f32],
}

impl Pass for NormModulate<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let Self { h, gamma, mods, width, shift, scale, x } = self;
        let hd = gamma.len();
        for ((hr, xr), m) in h.chunks_exact(hd).zip(x.chunks_exact_mut(hd)).zip(mods.chunks_exact(width)) {
            let mean = lane_sum(hr, |v| v) / hd as f32;
            let var = lane_sum(hr, |v| (v - mean) * (v - mean)) / hd as f32;
            let inv = 1.0 / (var + LN_EPS).sqrt();
            for ((((xo, &hv), &g), &sh), &sc) in
                xr.iter_mut().zip(hr).zip(gamma).zip(&m[shift..shift + hd]).zip(&m[scale..scale + hd])
            {
                let v = (hv - mean) * inv * g;
                *xo = v * sc + v + sh;
            }
        }
    }
}

/// `h[r] += gate_r ⊙ o[r]` for every row, gate_r the H values from column `gate` of row r of
/// `mods` ([rows, width]).
struct GatedResidual<'a> {
    h: &'a mut [f32],
    o: &'a [f32],
    mods: &'a [f32],
    width: usize,
    gate: usize,
}

impl Pass for GatedResidual<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let Self { h, o, mods, width, gate } = self;
        let hd = h.len() / (mods.len() / width).max(1);
        for ((hr, or), m) in h.chunks_exact_mut(hd).zip(o.chunks_exact(hd)).zip(mods.chunks_exact(width)) {
            for ((hv, &ov), &g) in hr.iter_mut().zip(or).zip(&m[gate..gate + hd]) {
                *hv += g * ov;
            }
        }
    }
}

/// Scores of a query tile → attention weights, in place: `scores` [rows, span.len()] of
/// queries i0.. against keys `span`. Query i sees keys [max(i + 1 − context, oldest), i]: its
/// scores get ×`scale` and the TISA term f(−(i − key)) (`past`), a softmax over them in frame
/// order, and every other key weight exactly 0.
struct SoftmaxRows<'a> {
    scores: &'a mut [f32],
    span: Range<usize>,
    i0: usize,
    scale: f32,
    past: &'a [f32],
    oldest: usize,
    context: usize,
}

impl Pass for SoftmaxRows<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let Self { scores, span, i0, scale, past, oldest, context } = self;
        for (r, s) in scores.chunks_exact_mut(span.len()).enumerate() {
            let i = i0 + r;
            let first = (i + 1).saturating_sub(context).max(oldest);
            let seen = first - span.start..i + 1 - span.start;
            // Keys first..=i are at distances i − first down to 0.
            let bias = &past[context - 1 - (i - first)..context];
            let row = &mut s[seen.clone()];
            row.iter_mut().zip(bias).for_each(|(v, &b)| *v = *v * scale + b);
            let max = lane_max(row);
            row.iter_mut().for_each(|v| *v = exp_fast(*v - max));
            let inv = 1.0 / lane_sum(row, |v| v);
            row.iter_mut().for_each(|v| *v *= inv);
            s[..seen.start].fill(0.0);
            s[seen.end..].fill(0.0);
        }
    }
}

/// The buffers a step's products and passes write, kept by the stream between steps so that a
/// step neither allocates them nor faults their pages in again (the modulation alone is 150 MB
/// for 400 frames of the paper's network).
#[derive(Debug, Default)]
pub(crate) struct CpuScratch {
    mods: Vec<f32>,
    x: Vec<f32>,
    qkv: Vec<f32>,
    y: Vec<f32>,
    o: Vec<f32>,
    f: Vec<f32>,
}

/// Keys and values of one block at one denoising step for frames [start, start + len) of each
/// item: what later frames attend to, trimmed to the context. The keys are packed as columns
/// once, per item and head, as frames arrive (repacking a chunk's whole context had been 40 %
/// of its attention at 8–10 frames); the values are rows, [len][H] per item.
#[derive(Debug, Default)]
pub(crate) struct CpuKv {
    start: usize,
    len: usize,
    /// [item][head]: the head's keys of frames start.., column j = frame start + j.
    keys: Vec<Vec<PackedLinear>>,
    values: Vec<Vec<f32>>,
}

impl CpuKv {
    /// Adds the keys and values of frames from `at` on (from `qkv` [B·n, 3H], `heads` heads);
    /// a gap or a restart drops what was held.
    fn append(&mut self, at: usize, qkv: &[f32], b: usize, n: usize, hd: usize, heads: usize) {
        if self.values.len() != b || self.start + self.len != at || self.keys.first().is_some_and(|k| k.len() != heads)
        {
            self.keys = (0..b).map(|_| (0..heads).map(|_| PackedLinear::empty()).collect()).collect();
            self.values = vec![Vec::new(); b];
            self.start = at;
            self.len = 0;
        }
        let dh = hd / heads.max(1);
        for (item, (keys, values)) in self.keys.iter_mut().zip(&mut self.values).enumerate() {
            let row = |r: usize| &qkv[(item * n + r) * 3 * hd..(item * n + r + 1) * 3 * hd];
            for (head, kt) in keys.iter_mut().enumerate() {
                // Cannot fail: every column is a whole head's slice of a qkv row.
                kt.push_columns(dh, n, |r| &row(r)[hd + head * dh..2 * hd]);
            }
            for r in 0..n {
                values.extend_from_slice(&row(r)[2 * hd..]);
            }
        }
        self.len += n;
    }

    /// Drops frames before `keep_from` in whole panels of packed keys, so `start` keeps its
    /// place on the panel grid: up to a panel's frames before `keep_from` stay, and attention
    /// gives them weight exactly 0 as it does any key before a query's context.
    fn trim(&mut self, keep_from: usize) {
        let panel = PackedLinear::PANEL;
        let drop = keep_from.saturating_sub(self.start).min(self.len) / panel * panel;
        if drop == 0 {
            return;
        }
        let hd = self.values.first().map_or(0, |v| v.len() / self.len.max(1));
        for v in &mut self.values {
            v.drain(..drop * hd);
        }
        for kt in self.keys.iter_mut().flatten() {
            kt.drop_panels(drop / panel);
        }
        self.start += drop;
        self.len -= drop;
    }
}
