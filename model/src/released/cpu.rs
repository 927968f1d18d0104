//! The released ε-network's denoising step on the CPU kernels: the same computation as
//! [`ReleasedNet::predict_eps_backend`] (spec §c.5–c.10), on plain buffers and packed weights.
//!
//! Why: on burn's operations a full-size step (H 1280 × 12 blocks, 400 frames) was 2× slower
//! than the authors' PyTorch modules on the same CPU, and every released checkpoint runs it
//! 10–1000 times a line. Here a step is a few dozen packed products (weights packed once, at
//! load) and single passes for the norms, modulations, GLU, depthwise conv and residuals:
//!
//! - every block's adaLN modulation in one product: the blocks share LN(SiLU(c)), and each
//!   block's LayerNorm affine folds into its own weight rows (γ) and bias (β·W);
//! - the attention's three projections in one product, its positional projection of the fixed
//!   sinusoid table computed once at load (it depends on no input), and each (item, head) in
//!   query tiles against keys packed once per step;
//! - the MLP's GELU as fc1's epilogue; BatchNorm folded at load, as on the backend path.
//!
//! Attention keeps the authors' semantics exactly: strictly causal (the diagonal masked), the
//! relative shift S_ij = P_{T−1−(i−j)}, the √H divisor, and row 0, whose every logit is masked
//! to −1e9, averaging all T values uniformly. Results differ from the backend path by rounding:
//! summation order, the folded affines, and the polynomial e^x of the softmax, SiLU, GLU and
//! GELU (tests: within 1e-5 of each tensor's scale).

use std::sync::Mutex;

use rayon::prelude::*;

use super::{NORM_EPS, PLAIN_EPS, ReleasedCondition, ReleasedNet, WINDOW_FRAMES, step_rows};
use crate::gemm::{Epilogue, PackedLinear, WeightPrecision, host_values as values};
use crate::kernels::{Pass, exp_fast, lane_max, lane_sum, silu_scalar, wide};

/// Queries per attention tile.
const QUERY_TILE: usize = 16;

/// Multiply-adds of a step's attention above which its (item, head) tasks run on rayon's
/// threads: every 400-frame window with more than one head task is above it.
const PARALLEL_ATTENTION_MACS: usize = 1 << 21;

/// LayerNorm's affine, when it has one.
struct Affine {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl Affine {
    fn of(norm: &burn::nn::LayerNorm) -> Option<Self> {
        let gamma = values(norm.gamma.val())?;
        let beta = match &norm.beta {
            Some(b) => values(b.val())?,
            None => vec![0.0; gamma.len()],
        };
        Some(Self { gamma, beta })
    }
}

/// One released block's weights for the CPU path.
struct CpuBlock {
    attn_norm: Affine,
    qkv: PackedLinear,
    out: PackedLinear,
    /// pos_proj(pe[..T]) of each head, as T columns of d_h: [head] of [d_h, T].
    pos: Vec<PackedLinear>,
    u_bias: Vec<f32>,
    v_bias: Vec<f32>,
    conv_norm: Affine,
    pw1: PackedLinear,
    /// Depthwise taps [H][3].
    dw: Vec<f32>,
    bn_scale: Vec<f32>,
    bn_shift: Vec<f32>,
    pw2: PackedLinear,
    fc1: PackedLinear,
    fc2: PackedLinear,
}

/// A [`ReleasedNet`]'s step, packed for the CPU.
pub(super) struct CpuReleasedNet {
    hidden: usize,
    heads: usize,
    motion: usize,
    step_freqs: Vec<f32>,
    step1: PackedLinear,
    step2: PackedLinear,
    /// The motion encoder Conv1d (k = 3) over its unfolded taps: [3·D, H].
    encoder: PackedLinear,
    /// Every block's [shift1, scale1, gate1, shift2, scale2, gate2] from LN(SiLU(c)), the
    /// blocks' adaLN affines folded in: [H, 6H·blocks].
    modulation: PackedLinear,
    /// The final layer's [shift, scale] from SiLU(c): [H, 2H].
    final_modulation: PackedLinear,
    blocks: Vec<CpuBlock>,
    decoder: PackedLinear,
    /// Kept between steps so that a step neither allocates nor faults in its buffers (the
    /// modulation alone is 147 MB for one full-size window).
    scratch: Mutex<Scratch>,
}

impl std::fmt::Debug for CpuReleasedNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CpuReleasedNet")
            .field("hidden", &self.hidden)
            .field("blocks", &self.blocks.len())
            .field("precision", &self.precision())
            .finish_non_exhaustive()
    }
}

#[derive(Debug, Default)]
struct Scratch {
    s: Vec<f32>,
    ns: Vec<f32>,
    mods: Vec<f32>,
    fmods: Vec<f32>,
    h: Vec<f32>,
    y: Vec<f32>,
    a: Vec<f32>,
    qkv: Vec<f32>,
    att: Vec<f32>,
    o: Vec<f32>,
    wide: Vec<f32>,
    g: Vec<f32>,
}

impl CpuReleasedNet {
    /// Packs `net`'s weights; `None` if one cannot be read back or a shape is not the
    /// released one.
    pub(super) fn new(net: &ReleasedNet) -> Option<Self> {
        let dims = net.dims;
        let (h, heads, d) = (dims.hidden, dims.heads, dims.motion);
        if heads == 0 || !h.is_multiple_of(heads) {
            return None;
        }
        let dh = h / heads;
        // Modulation: W'[kk][j] = γ[kk]·W[kk][j], b' = b + β·W, blocks side by side.
        let width = 6 * h;
        let mut joint = vec![0.0f32; h * width * net.blocks.len()];
        let mut joint_bias = Vec::with_capacity(width * net.blocks.len());
        let total = width * net.blocks.len();
        for (j, blk) in net.blocks.iter().enumerate() {
            let Affine { gamma, beta } = Affine::of(&blk.ada_norm)?;
            let w = values(blk.ada_linear.weight.val())?;
            let b = match &blk.ada_linear.bias {
                Some(b) => values(b.val())?,
                None => vec![0.0; width],
            };
            if w.len() != h * width || b.len() != width {
                return None;
            }
            for kk in 0..h {
                for c in 0..width {
                    joint[kk * total + j * width + c] = gamma[kk] * w[kk * width + c];
                }
            }
            joint_bias.extend((0..width).map(|c| {
                let folded: f64 = (0..h).map(|kk| f64::from(beta[kk]) * f64::from(w[kk * width + c])).sum();
                (f64::from(b[c]) + folded) as f32
            }));
        }
        let blocks = net
            .blocks
            .iter()
            .map(|blk| {
                let att = &blk.attention;
                let (q, k, v) =
                    (values(att.query.weight.val())?, values(att.key.weight.val())?, values(att.value.weight.val())?);
                let bias = |l: &burn::nn::Linear| l.bias.as_ref().map_or(Some(vec![0.0; h]), |b| values(b.val()));
                let (qb, kb, vb) = (bias(&att.query)?, bias(&att.key)?, bias(&att.value)?);
                if q.len() != h * h || k.len() != h * h || v.len() != h * h {
                    return None;
                }
                let rows: Vec<f32> = (0..h)
                    .flat_map(|kk| [&q, &k, &v].into_iter().flat_map(move |w| w[kk * h..(kk + 1) * h].iter().copied()))
                    .collect();
                let qkv_bias: Vec<f32> = [qb, kb, vb].concat();
                // P = pe[..T] · W_pos (no bias), [T, H], as one packed product.
                let pe = values(att.pe.clone().narrow(0, 0, WINDOW_FRAMES))?;
                let mut p = vec![0.0f32; WINDOW_FRAMES * h];
                let wp = PackedLinear::from_linear(&att.pos)?;
                if wp.k() != h || wp.n() != h || pe.len() != p.len() {
                    return None;
                }
                wp.forward(&pe, &mut p);
                let pos = (0..heads)
                    .map(|head| PackedLinear::from_columns(dh, WINDOW_FRAMES, |r| &p[r * h + head * dh..]))
                    .collect::<Option<Vec<_>>>()?;
                let conv = &blk.conv;
                let dw = values(conv.dw.weight.val())?;
                if dw.len() != 3 * h {
                    return None;
                }
                Some(CpuBlock {
                    attn_norm: Affine::of(&att.norm)?,
                    qkv: PackedLinear::new(&rows, h, 3 * h, Some(&qkv_bias))?,
                    out: PackedLinear::from_linear(&att.out)?,
                    pos,
                    u_bias: values(att.u_bias.clone())?,
                    v_bias: values(att.v_bias.clone())?,
                    conv_norm: Affine::of(&conv.norm)?,
                    pw1: PackedLinear::from_conv1d(&conv.pw1)?,
                    dw,
                    bn_scale: values(conv.bn_scale.clone())?,
                    bn_shift: values(conv.bn_shift.clone())?,
                    pw2: PackedLinear::from_conv1d(&conv.pw2)?,
                    fc1: PackedLinear::from_linear(&blk.fc1)?.with_epilogue(Epilogue::GeluTanh),
                    fc2: PackedLinear::from_linear(&blk.fc2)?,
                })
            })
            .collect::<Option<Vec<_>>>()?;
        if net.encoder.weight.dims() != [h, d, 3] {
            return None;
        }
        Some(Self {
            hidden: h,
            heads,
            motion: d,
            step_freqs: net.step_freqs.clone(),
            step1: PackedLinear::from_linear(&net.step1)?,
            step2: PackedLinear::from_linear(&net.step2)?,
            encoder: PackedLinear::from_conv1d(&net.encoder)?,
            modulation: PackedLinear::new(&joint, h, total, Some(&joint_bias))?,
            final_modulation: PackedLinear::from_linear(&net.final_linear)?,
            blocks,
            decoder: PackedLinear::from_conv1d(&net.decoder)?,
            scratch: Mutex::new(Scratch::default()),
        })
    }

    /// These weights in `precision`: every product of a step (the positional table stays f32,
    /// as keys do).
    pub(super) fn with_precision(self, precision: WeightPrecision) -> Self {
        let to = |w: PackedLinear| w.to_precision(precision);
        Self {
            step1: to(self.step1),
            step2: to(self.step2),
            encoder: to(self.encoder),
            modulation: to(self.modulation),
            final_modulation: to(self.final_modulation),
            decoder: to(self.decoder),
            blocks: self
                .blocks
                .into_iter()
                .map(|b| CpuBlock {
                    qkv: to(b.qkv),
                    out: to(b.out),
                    pw1: to(b.pw1),
                    pw2: to(b.pw2),
                    fc1: to(b.fc1),
                    fc2: to(b.fc2),
                    ..b
                })
                .collect(),
            ..self
        }
    }

    /// How the step's weights are held.
    pub(super) fn precision(&self) -> WeightPrecision {
        self.decoder.precision()
    }

    /// n′ for each item: [B, H].
    fn step_embedding(&self, steps: &[usize]) -> Vec<f32> {
        let h = self.hidden;
        let table = step_rows(&self.step_freqs, steps);
        let mut mid = vec![0.0; steps.len() * h];
        self.step1.forward(&table, &mut mid);
        mid.iter_mut().for_each(|v| *v = silu_scalar(*v));
        let mut emb = vec![0.0; steps.len() * h];
        self.step2.forward(&mid, &mut emb);
        emb.iter_mut().for_each(|v| *v = silu_scalar(*v));
        emb
    }

    /// ε̂ for `x` ([B, T, D] values) under `cond` (its host z_l), one step per item: [B·T·D].
    /// `None` when the sizes do not fit (the caller has checked them against the tensors).
    pub(super) fn predict_eps(&self, x: &[f32], cond: &ReleasedCondition, steps: &[usize]) -> Option<Vec<f32>> {
        let (hd, d) = (self.hidden, self.motion);
        let z_l = cond.host.as_deref()?;
        let b = steps.len();
        let t = z_l.len() / (b * hd).max(1);
        if b == 0 || t == 0 || t > WINDOW_FRAMES || z_l.len() != b * t * hd || x.len() != b * t * d {
            return None;
        }
        let mut own = Scratch::default();
        let mut held = self.scratch.try_lock();
        let scratch = match held.as_deref_mut() {
            Ok(s) => s,
            // Another step on this network is running: this one brings its own buffers.
            Err(_) => &mut own,
        };
        let rows = b * t;
        let width = self.modulation.n();
        let Scratch { s, ns, mods, fmods, h, y, a, qkv, att, o, wide: w2, g } = scratch;
        for (buf, len) in [
            (&mut *s, rows * hd),
            (&mut *ns, rows * hd),
            (&mut *mods, rows * width),
            (&mut *fmods, rows * 2 * hd),
            (&mut *h, rows * hd),
            (&mut *y, rows * hd),
            (&mut *a, rows * hd),
            (&mut *qkv, rows * 3 * hd),
            (&mut *att, rows * hd),
            (&mut *o, rows * hd),
            (&mut *w2, rows * 4 * hd),
            (&mut *g, rows * hd),
        ] {
            buf.resize(len, 0.0);
        }
        // c = z_l + n′ (per item), then SiLU(c); the blocks read LN(SiLU(c)).
        let n_emb = self.step_embedding(steps);
        for (r, sr) in s.chunks_exact_mut(hd).enumerate() {
            let (zr, er) = (&z_l[r * hd..(r + 1) * hd], &n_emb[(r / t) * hd..(r / t + 1) * hd]);
            for ((sv, &zv), &ev) in sr.iter_mut().zip(zr).zip(er) {
                *sv = silu_scalar(zv + ev);
            }
        }
        self.final_modulation.forward(s, fmods);
        wide(NormRows { hd, src: s, affine: None, eps: NORM_EPS as f32, modulate: None, out: ns });
        self.modulation.forward(ns, mods);
        // Motion encoder: replicate-padded k = 3 taps of each item's frames.
        let mut taps = vec![0.0; rows * 3 * d];
        for item in 0..b {
            for f in 0..t {
                for j in 0..3 {
                    let src = (f + j).saturating_sub(1).min(t - 1);
                    let dst = ((item * t + f) * 3 + j) * d;
                    taps[dst..dst + d].copy_from_slice(&x[(item * t + src) * d..(item * t + src + 1) * d]);
                }
            }
        }
        self.encoder.forward(&taps, h);
        for (j, blk) in self.blocks.iter().enumerate() {
            let part = |p: usize| (6 * j + p) * hd;
            // y = modulate(LN(x), shift1, scale1); the attention reads LN_attn(y).
            wide(NormRows {
                hd,
                src: h,
                affine: None,
                eps: PLAIN_EPS as f32,
                modulate: Some((mods, width, part(0), part(1))),
                out: y,
            });
            wide(NormRows { hd, src: y, affine: Some(&blk.attn_norm), eps: NORM_EPS as f32, modulate: None, out: a });
            blk.qkv.forward(a, qkv);
            self.attention(blk, qkv, b, t, att)?;
            blk.out.forward(att, o);
            // y1 = y + MHSA, in y.
            y.iter_mut().zip(o.iter()).for_each(|(yv, &ov)| *yv += ov);
            // Conformer convolution module on y1.
            wide(NormRows { hd, src: y, affine: Some(&blk.conv_norm), eps: NORM_EPS as f32, modulate: None, out: a });
            blk.pw1.forward(a, &mut w2[..rows * 2 * hd]);
            wide(Glu { hd, wide: &w2[..rows * 2 * hd], out: g });
            wide(DepthwiseBnSwish {
                src: g,
                dw: &blk.dw,
                scale: &blk.bn_scale,
                shift: &blk.bn_shift,
                frames: t,
                out: a,
            });
            blk.pw2.forward(a, o);
            // x = x + gate1 ⊙ (y1 + conv).
            wide(GatedBranch { hd, h, y, o, mods, width, gate: part(2) });
            // MLP.
            wide(NormRows {
                hd,
                src: h,
                affine: None,
                eps: PLAIN_EPS as f32,
                modulate: Some((mods, width, part(3), part(4))),
                out: a,
            });
            blk.fc1.forward(a, w2);
            blk.fc2.forward(w2, o);
            wide(GatedBranch { hd, h, y: &[], o, mods, width, gate: part(5) });
        }
        wide(NormRows {
            hd,
            src: h,
            affine: None,
            eps: PLAIN_EPS as f32,
            modulate: Some((fmods, 2 * hd, 0, hd)),
            out: a,
        });
        let mut eps = vec![0.0; rows * d];
        self.decoder.forward(a, &mut eps);
        Some(eps)
    }

    /// Relative-position attention of every (item, head): `qkv` [B·T, 3H] → `out` [B·T, H].
    fn attention(&self, blk: &CpuBlock, qkv: &[f32], b: usize, t: usize, out: &mut [f32]) -> Option<()> {
        let (hd, heads) = (self.hidden, self.heads);
        let dh = hd / heads;
        let tasks: Vec<(usize, usize)> = (0..b).flat_map(|item| (0..heads).map(move |head| (item, head))).collect();
        let run = |&(item, head): &(usize, usize)| self.attention_head(blk, qkv, t, item, head);
        let parallel = tasks.len() > 1 && 3 * tasks.len() * t * t * dh / 2 >= PARALLEL_ATTENTION_MACS;
        let outs: Vec<Vec<f32>> =
            if parallel { tasks.par_iter().map(run).collect::<Option<_>>() } else { tasks.iter().map(run).collect() }?;
        for (&(item, head), y) in tasks.iter().zip(&outs) {
            for (r, yr) in y.chunks_exact(dh).enumerate() {
                let at = (item * t + r) * hd + head * dh;
                out[at..at + dh].copy_from_slice(yr);
            }
        }
        Some(())
    }

    /// One item's and head's output, [T][d_h]. Query i ≥ 1 sees keys 0..i with logits
    /// ((q_i + u)·k_j + (q_i + v)·P_{T−1−(i−j)}) / √H; query 0 sees none, so (as the −1e9
    /// fill makes it in the authors' code) it averages every value.
    fn attention_head(&self, blk: &CpuBlock, qkv: &[f32], t: usize, item: usize, head: usize) -> Option<Vec<f32>> {
        let hd = self.hidden;
        let dh = hd / self.heads;
        let scale = (1.0 / (hd as f64).sqrt()) as f32;
        let row = |j: usize| &qkv[(item * t + j) * 3 * hd..(item * t + j + 1) * 3 * hd];
        let mut y = vec![0.0f32; t * dh];
        let uniform = 1.0 / t as f32;
        for j in 0..t {
            let v = &row(j)[2 * hd + head * dh..2 * hd + (head + 1) * dh];
            y[..dh].iter_mut().zip(v).for_each(|(o, &vv)| *o += uniform * vv);
        }
        if t == 1 {
            return Some(y);
        }
        let keys = PackedLinear::from_columns(dh, t, |j| &row(j)[hd + head * dh..])?;
        let pos = blk.pos.get(head)?;
        let (u, vb) = (&blk.u_bias[head * dh..(head + 1) * dh], &blk.v_bias[head * dh..(head + 1) * dh]);
        let (mut qu, mut qv, mut content, mut position) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut values = PackedLinear::empty();
        for i0 in (1..t).step_by(QUERY_TILE) {
            let i1 = (i0 + QUERY_TILE).min(t);
            let rows = i1 - i0;
            // Keys 0..i1 − 1 (the last query's); P rows T − i1 ..= T − 2 from a panel boundary.
            let keys_end = i1 - 1;
            let p0 = (t - i1) / PackedLinear::PANEL * PackedLinear::PANEL;
            // The table is WINDOW_FRAMES long: shorter windows read its first t rows, as the
            // backend narrows it.
            let p_end = t - 1;
            qu.clear();
            qv.clear();
            for i in i0..i1 {
                let q = &row(i)[head * dh..(head + 1) * dh];
                qu.extend(q.iter().zip(u).map(|(a, b)| a + b));
                qv.extend(q.iter().zip(vb).map(|(a, b)| a + b));
            }
            content.resize(rows * keys_end, 0.0);
            position.resize(rows * (p_end - p0), 0.0);
            if !keys.forward_columns(&qu, 0..keys_end, &mut content)
                || !pos.forward_columns(&qv, p0..p_end, &mut position)
                || !values.refill_rows(keys_end, dh, |j| &row(j)[2 * hd + head * dh..])
            {
                return None;
            }
            wide(RelativeSoftmax { content: &mut content, position: &position, keys: keys_end, p0, t, i0, scale });
            values.forward(&content, &mut y[i0 * dh..i1 * dh]);
        }
        Some(y)
    }
}

/// `out[r] = norm(src[r])`: LayerNorm over H (mean, biased variance, `eps`), then the affine
/// when given, then `modulate(·, shift, scale)` = v·scale + v + shift when given (shift and
/// scale the H values at those columns of row r of `mods` [rows, width]).
struct NormRows<'a> {
    hd: usize,
    src: &'a [f32],
    affine: Option<&'a Affine>,
    eps: f32,
    modulate: Option<(&'a [f32], usize, usize, usize)>,
    out: &'a mut [f32],
}

impl Pass for NormRows<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let Self { hd, src, affine, eps, modulate, out } = self;
        for (r, (sr, or)) in src.chunks_exact(hd).zip(out.chunks_exact_mut(hd)).enumerate() {
            let mean = lane_sum(sr, |v| v) / hd as f32;
            let var = lane_sum(sr, |v| (v - mean) * (v - mean)) / hd as f32;
            let inv = 1.0 / (var + eps).sqrt();
            for (o, &v) in or.iter_mut().zip(sr) {
                *o = (v - mean) * inv;
            }
            if let Some(Affine { gamma, beta }) = affine {
                for ((o, &g), &bt) in or.iter_mut().zip(gamma).zip(beta) {
                    *o = *o * g + bt;
                }
            }
            if let Some((mods, width, shift, scale)) = modulate {
                let m = &mods[r * width..(r + 1) * width];
                for ((o, &sh), &sc) in or.iter_mut().zip(&m[shift..shift + hd]).zip(&m[scale..scale + hd]) {
                    *o = *o * sc + *o + sh;
                }
            }
        }
    }
}

/// GLU over channels: `wide` [rows, 2H] → `out` [rows, H], a ⊙ σ(b).
struct Glu<'a> {
    hd: usize,
    wide: &'a [f32],
    out: &'a mut [f32],
}

impl Pass for Glu<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let hd = self.hd;
        for (w, o) in self.wide.chunks_exact(2 * hd).zip(self.out.chunks_exact_mut(hd)) {
            let (a, g) = w.split_at(hd);
            for ((ov, &av), &gv) in o.iter_mut().zip(a).zip(g) {
                *ov = av * (1.0 / (1.0 + exp_fast(-gv)));
            }
        }
    }
}

/// The depthwise k = 3 conv over each item's `frames` rows (edges replicated), then the folded
/// BatchNorm and Swish: `src` [B·T, H] → `out` [B·T, H].
struct DepthwiseBnSwish<'a> {
    src: &'a [f32],
    dw: &'a [f32],
    scale: &'a [f32],
    shift: &'a [f32],
    frames: usize,
    out: &'a mut [f32],
}

impl Pass for DepthwiseBnSwish<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let Self { src, dw, scale, shift, frames, out } = self;
        let hd = scale.len();
        for (r, or) in out.chunks_exact_mut(hd).enumerate() {
            let (item, f) = (r / frames, r % frames);
            let at = |ff: usize| &src[(item * frames + ff) * hd..(item * frames + ff + 1) * hd];
            let (prev, cur, next) = (at(f.saturating_sub(1)), at(f), at((f + 1).min(frames - 1)));
            for (c, o) in or.iter_mut().enumerate() {
                let w = &dw[3 * c..3 * c + 3];
                let v = w[0] * prev[c] + w[1] * cur[c] + w[2] * next[c];
                let v = v * scale[c] + shift[c];
                *o = silu_scalar(v);
            }
        }
    }
}

/// `h[r] += gate_r ⊙ (y[r] + o[r])` (or `gate_r ⊙ o[r]` with `y` empty), gate_r the H values
/// at column `gate` of row r of `mods` [rows, width].
struct GatedBranch<'a> {
    hd: usize,
    h: &'a mut [f32],
    y: &'a [f32],
    o: &'a [f32],
    mods: &'a [f32],
    width: usize,
    gate: usize,
}

impl Pass for GatedBranch<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let Self { hd, h, y, o, mods, width, gate } = self;
        for (r, (hr, or)) in h.chunks_exact_mut(hd).zip(o.chunks_exact(hd)).enumerate() {
            let g = &mods[r * width + gate..r * width + gate + hd];
            if y.is_empty() {
                for ((hv, &ov), &gv) in hr.iter_mut().zip(or).zip(g) {
                    *hv += gv * ov;
                }
            } else {
                let yr = &y[r * hd..(r + 1) * hd];
                for (((hv, &ov), &gv), &yv) in hr.iter_mut().zip(or).zip(g).zip(yr) {
                    *hv += gv * (yv + ov);
                }
            }
        }
    }
}

/// Scores of a query tile → attention weights, in `content` ([rows, keys], queries i0..):
/// query i's logits over keys 0..i are (content + position at column T−1−i+j−p0) · scale,
/// softmaxed in key order; keys i.. get weight exactly 0.
struct RelativeSoftmax<'a> {
    content: &'a mut [f32],
    position: &'a [f32],
    keys: usize,
    p0: usize,
    t: usize,
    i0: usize,
    scale: f32,
}

impl Pass for RelativeSoftmax<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let Self { content, position, keys, p0, t, i0, scale } = self;
        let pw = position.len() / (content.len() / keys.max(1)).max(1);
        for (r, c) in content.chunks_exact_mut(keys).enumerate() {
            let i = i0 + r;
            let p = &position[r * pw + (t - 1 - i - p0)..r * pw + (t - 1 - p0)];
            let seen = &mut c[..i];
            seen.iter_mut().zip(p).for_each(|(v, &pv)| *v = (*v + pv) * scale);
            let max = lane_max(seen);
            seen.iter_mut().for_each(|v| *v = exp_fast(*v - max));
            let inv = 1.0 / lane_sum(seen, |v| v);
            seen.iter_mut().for_each(|v| *v *= inv);
            c[i..].fill(0.0);
        }
    }
}
