//! A packed f32 matrix product for the CPU inference path: `out = a · W + bias` with W packed
//! once, at load, into column panels that the micro-kernel streams in order.
//!
//! Why not the backend's matmul: a streamed denoising step multiplies 8–40 rows by each
//! weight, where burn's per-call cost (allocation, layout checks, re-packing W every call)
//! outweighs the arithmetic. Packing W once and writing into caller-owned buffers leaves only
//! the arithmetic.
//!
//! Every output element is `bias + Σ_k a[i][k]·W[k][j]`, accumulated in k order by one fused
//! multiply-add per term, whatever the row count, the row's position, the column's panel or
//! the number of threads. So a row's result depends on that row alone: a streamed chunk gets
//! bit for bit what the whole line gets. SIMD width is picked at run time (pulp: AVX2 + FMA,
//! SSE4, NEON or scalar; AVX-512 would need pulp's `x86-v4` feature), without `unsafe` here.

use std::ops::Range;

use pulp::{Arch, Simd, WithSimd};
use rayon::prelude::*;

/// Output columns per packed panel (two AVX2 vectors).
const NR: usize = 16;
/// Rows per micro-tile: 6 × 2 accumulators, 2 weight vectors and a broadcast fit the 16
/// AVX2 registers (a last tile of fewer rows has its own kernel, never a one-row loop, whose
/// chain of dependent multiply-adds would run at a quarter of the rate).
const MR: usize = 6;
/// Terms of k per block: a panel's block (KC × 16 floats, 16 KiB) stays in L1.
const KC: usize = 256;
/// Multiply-adds above which a product is split across rayon's threads (by rows).
const PARALLEL_MACS: usize = 1 << 22;

/// A linear layer's weight [k, n] and optional bias [n], packed as ⌈n/16⌉ panels of [k][16] (zero past
/// column n).
#[derive(Debug, Clone)]
pub struct PackedLinear {
    k: usize,
    n: usize,
    panels: Vec<f32>,
    bias: Option<Vec<f32>>,
}

impl PackedLinear {
    /// Packs `weight` ([k, n], row-major, as burn's `Linear` holds it) and an optional bias.
    /// `None` when the lengths do not fit.
    pub fn new(weight: &[f32], k: usize, n: usize, bias: Option<&[f32]>) -> Option<Self> {
        if weight.len() != k.checked_mul(n)? || bias.is_some_and(|b| b.len() != n) {
            return None;
        }
        let packed = Self::from_rows(k, n, |kk| &weight[kk * n..])?;
        Some(Self { bias: bias.map(<[f32]>::to_vec), ..packed })
    }

    /// A [k, n] weight without a bias from its rows, `row(kk)` of length ≥ n (one head's
    /// slice of attention values, say).
    pub fn from_rows<'a>(k: usize, n: usize, row: impl Fn(usize) -> &'a [f32]) -> Option<Self> {
        if k == 0 || n == 0 {
            return None;
        }
        let mut panels = vec![0.0; n.div_ceil(NR) * k * NR];
        for kk in 0..k {
            let src = row(kk).get(..n)?;
            for (p, cols) in src.chunks(NR).enumerate() {
                panels[(p * k + kk) * NR..(p * k + kk) * NR + cols.len()].copy_from_slice(cols);
            }
        }
        Some(Self { k, n, panels, bias: None })
    }

    /// A [k, n] weight without a bias from its columns, `column(j)` of length ≥ k (attention's
    /// keys, for scores q · kᵀ).
    pub fn from_columns<'a>(k: usize, n: usize, column: impl Fn(usize) -> &'a [f32]) -> Option<Self> {
        if k == 0 || n == 0 {
            return None;
        }
        let mut panels = vec![0.0; n.div_ceil(NR) * k * NR];
        for j in 0..n {
            let (p, c) = (j / NR, j % NR);
            for (kk, &v) in column(j).get(..k)?.iter().enumerate() {
                panels[(p * k + kk) * NR + c] = v;
            }
        }
        Some(Self { k, n, panels, bias: None })
    }

    /// Input width.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Output width.
    pub fn n(&self) -> usize {
        self.n
    }

    /// `out[i] = a[i] · W + bias` for the `a.len() / k` rows of `a` ([m, k] → [m, n]).
    /// `out` must hold m·n values (it is overwritten); extra values are left alone.
    pub fn forward(&self, a: &[f32], out: &mut [f32]) {
        let m = (a.len() / self.k).min(out.len() / self.n);
        let (a, out) = (&a[..m * self.k], &mut out[..m * self.n]);
        if m == 0 {
            return;
        }
        // Blocks of whole rows, each through every panel (a panel stays in L1 while the
        // block's rows, at most MAX_ROW_BLOCK, stay in L2); threads take whole blocks and
        // write their own part of `out`.
        // With one thread, stay on the caller's: handing the work to rayon's only worker and
        // waiting for it costs a wake-up, which on a loaded machine can outlast the product.
        let parallel = m * self.n * self.k >= PARALLEL_MACS && rayon::current_num_threads() > 1;
        let tasks = if parallel { 2 * rayon::current_num_threads() } else { 1 };
        let block = m.div_ceil(tasks).next_multiple_of(MR).min(MAX_ROW_BLOCK);
        let run = |(i, out): (usize, &mut [f32])| {
            let rows = out.len() / self.n;
            let a = &a[i * block * self.k..(i * block + rows) * self.k];
            Arch::new().dispatch(Rows { w: self, a, out });
        };
        if parallel && m > block {
            out.par_chunks_mut(block * self.n).enumerate().for_each(run);
        } else {
            out.chunks_mut(block * self.n).enumerate().for_each(run);
        }
    }
}

/// Most rows one pass through the panels takes (256 rows of k = 640 are 640 KiB).
const MAX_ROW_BLOCK: usize = 256;

/// Rows of the product: `out` [rows, n] = a [rows, k] · W + bias, panel by panel.
struct Rows<'a> {
    w: &'a PackedLinear,
    a: &'a [f32],
    out: &'a mut [f32],
}

impl WithSimd for Rows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        match S::F32_LANES {
            16 => rows::<S, 1>(simd, self),
            8 => rows::<S, 2>(simd, self),
            4 => rows::<S, 4>(simd, self),
            _ => rows_scalar(self),
        }
    }
}

/// The product in blocks of [`KC`] terms of k (a panel's slice stays in L1), each through every
/// panel in micro-tiles of [`MR`] rows (the last tile as many as are left), `V` vectors across.
/// A block continues the multiply-add chain of the one before from the partial sums it stored,
/// so every element gets one chain in k order; the bias is added as the last block stores.
#[inline(always)]
fn rows<S: Simd, const V: usize>(simd: S, job: Rows<'_>) {
    let Rows { w: lin, a, out } = job;
    let (k, n) = (lin.k, lin.n);
    let Ok(panels) = bytemuck::try_cast_slice::<f32, S::f32s>(&lin.panels) else { return rows_scalar(Rows { w: lin, a, out }) };
    let m = a.len() / k;
    let mut packed_a = vec![0.0f32; m * KC.min(k)];
    for k0 in (0..k).step_by(KC) {
        let kc = KC.min(k - k0);
        let (first, last) = (k0 == 0, k0 + kc == k);
        // A's micro-tiles for this block, each interleaved: [kk][rows of the tile].
        for i0 in (0..m).step_by(MR) {
            let r_n = MR.min(m - i0);
            let dst = &mut packed_a[i0 * kc..(i0 + r_n) * kc];
            for r in 0..r_n {
                let row = &a[(i0 + r) * k + k0..(i0 + r) * k + k0 + kc];
                for (d, &x) in dst.iter_mut().skip(r).step_by(r_n).zip(row) {
                    *d = x;
                }
            }
        }
        for p in 0..n.div_ceil(NR) {
            let (w, _) = panels[(p * k + k0) * V..(p * k + k0 + kc) * V].as_chunks::<V>();
            let cols = p * NR..p * NR + NR.min(n - p * NR);
            let bias = lin.bias.as_deref().filter(|_| last).map(|b| &b[cols.clone()]);
            for i0 in (0..m).step_by(MR) {
                let xs = &packed_a[i0 * kc..(i0 + MR.min(m - i0)) * kc];
                let c = cols.clone();
                match MR.min(m - i0) {
                    6 => tile::<S, V, 6>(simd, w, xs, first, bias, out, n, i0, c),
                    5 => tile::<S, V, 5>(simd, w, xs, first, bias, out, n, i0, c),
                    4 => tile::<S, V, 4>(simd, w, xs, first, bias, out, n, i0, c),
                    3 => tile::<S, V, 3>(simd, w, xs, first, bias, out, n, i0, c),
                    2 => tile::<S, V, 2>(simd, w, xs, first, bias, out, n, i0, c),
                    _ => tile::<S, V, 1>(simd, w, xs, first, bias, out, n, i0, c),
                }
            }
        }
    }
}

/// One micro-tile of R rows: rows i0.. of `out` (row length n) at columns `cols`, from one k
/// block of a panel, `w` ([kk] → V vectors), and the tile's packed rows `xs` ([kk][R]).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn tile<S: Simd, const V: usize, const R: usize>(simd: S, w: &[[S::f32s; V]], xs: &[f32], first: bool, bias: Option<&[f32]>, out: &mut [f32], n: usize, i0: usize, cols: Range<usize>) {
    let (xs, _) = xs.as_chunks::<R>();
    let at = |r: usize| (i0 + r) * n + cols.start..(i0 + r) * n + cols.end;
    let mut acc: [[S::f32s; V]; R] = std::array::from_fn(|r| load::<S, V>(simd, first, &out[at(r)]));
    for (wk, xk) in w.iter().zip(xs) {
        for (acc_r, &x) in acc.iter_mut().zip(xk) {
            let x = simd.splat_f32s(x);
            for v in 0..V {
                acc_r[v] = simd.mul_add_f32s(x, wk[v], acc_r[v]);
            }
        }
    }
    for (r, acc_r) in acc.iter().enumerate() {
        store::<S, V>(acc_r, bias, &mut out[at(r)]);
    }
}

/// Zeros for a chain's start, else the partial sums an earlier k block stored in `out`.
#[inline(always)]
fn load<S: Simd, const V: usize>(simd: S, first: bool, out: &[f32]) -> [S::f32s; V] {
    if first {
        return [simd.splat_f32s(0.0); V];
    }
    let mut buf = [0.0f32; NR];
    buf[..out.len()].copy_from_slice(out);
    let vs: &[S::f32s] = bytemuck::cast_slice(&buf);
    std::array::from_fn(|v| vs[v])
}

/// Stores a tile row's sums, with the bias (if any) added when the chain is complete.
#[inline(always)]
fn store<S: Simd, const V: usize>(acc: &[S::f32s; V], bias: Option<&[f32]>, out: &mut [f32]) {
    let flat: &[f32] = bytemuck::cast_slice(acc.as_slice());
    match bias {
        Some(bias) => out.iter_mut().zip(flat).zip(bias).for_each(|((o, &s), &b)| *o = s + b),
        None => out.copy_from_slice(&flat[..out.len()]),
    }
}

/// Without SIMD lanes that divide a panel: the same sums with `f32::mul_add`.
fn rows_scalar(job: Rows<'_>) {
    let Rows { w: lin, a, out } = job;
    let (k, n) = (lin.k, lin.n);
    for (row, o) in a.chunks_exact(k).zip(out.chunks_exact_mut(n)) {
        for (p, w) in lin.panels.chunks_exact(k * NR).enumerate() {
            let mut acc = [0.0f32; NR];
            for (kk, &x) in row.iter().enumerate() {
                for (c, acc_c) in acc.iter_mut().enumerate() {
                    *acc_c = x.mul_add(w[kk * NR + c], *acc_c);
                }
            }
            for (c, (o, s)) in o[p * NR..].iter_mut().zip(acc).enumerate() {
                *o = lin.bias.as_ref().map_or(s, |b| s + b[p * NR + c]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2_654_435_761).max(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            })
            .collect()
    }

    fn naive(a: &[f32], w: &[f32], b: &[f32], k: usize, n: usize) -> Vec<f32> {
        a.chunks_exact(k).flat_map(|row| (0..n).map(move |j| b[j] as f64 + (0..k).map(|kk| row[kk] as f64 * w[kk * n + j] as f64).sum::<f64>())).map(|v| v as f32).collect()
    }

    #[test]
    fn products_match_a_double_precision_reference() {
        for (m, k, n) in [(1, 1, 1), (3, 5, 7), (4, 16, 16), (9, 160, 69), (17, 33, 300), (64, 640, 160)] {
            let (a, w, b) = (data(m * k, 1), data(k * n, 2), data(n, 3));
            let packed = PackedLinear::new(&w, k, n, Some(&b)).expect("fits");
            let mut out = vec![f32::NAN; m * n];
            packed.forward(&a, &mut out);
            let want = naive(&a, &w, &b, k, n);
            let err = out.iter().zip(&want).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(err <= 1e-5 * (k as f32).sqrt(), "[{m}, {k}] × [{k}, {n}]: max error {err}");
        }
    }

    #[test]
    fn a_row_gets_the_same_bits_whatever_rows_surround_it() {
        // k over one block of KC, so partial sums are stored and resumed.
        let (k, n) = (300, 300);
        let (a, w) = (data(37 * k, 4), data(k * n, 5));
        let packed = PackedLinear::new(&w, k, n, None).expect("fits");
        let mut whole = vec![0.0; 37 * n];
        packed.forward(&a, &mut whole);
        // Each row alone, and row ranges that cut the micro-tiles differently.
        for (start, len) in [(0, 1), (5, 1), (3, 7), (10, 27), (36, 1)] {
            let mut part = vec![0.0; len * n];
            packed.forward(&a[start * k..(start + len) * k], &mut part);
            assert_eq!(part, whole[start * n..(start + len) * n], "rows {start}..{}", start + len);
        }
        // A product big enough to run on several threads gives the same bits as one thread.
        let big = data(600 * k, 6);
        let mut threaded = vec![0.0; 600 * n];
        packed.forward(&big, &mut threaded);
        let mut serial = vec![0.0; 600 * n];
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
        pool.install(|| packed.forward(&big, &mut serial));
        assert_eq!(threaded, serial);
    }

    #[test]
    fn rows_and_columns_pack_the_same_weight() {
        let (k, n) = (37, 21);
        let w = data(k * n, 7);
        let a = data(5 * k, 8);
        let by_rows = PackedLinear::from_rows(k, n, |kk| &w[kk * n..]).expect("fits");
        let wt: Vec<f32> = (0..n).flat_map(|j| (0..k).map(|kk| w[kk * n + j]).collect::<Vec<_>>()).collect();
        let by_columns = PackedLinear::from_columns(k, n, |j| &wt[j * k..]).expect("fits");
        let plain = PackedLinear::new(&w, k, n, None).expect("fits");
        let mut outs = [vec![0.0; 5 * n], vec![0.0; 5 * n], vec![0.0; 5 * n]];
        for (p, out) in [&by_rows, &by_columns, &plain].into_iter().zip(&mut outs) {
            p.forward(&a, out);
        }
        assert_eq!(outs[0], outs[2]);
        assert_eq!(outs[1], outs[2]);
        assert!(PackedLinear::from_rows(k, n, |_| &w[..n - 1]).is_none(), "a short row is refused");
    }

    #[test]
    fn shapes_that_do_not_fit_are_refused() {
        assert!(PackedLinear::new(&[0.0; 6], 2, 4, None).is_none());
        assert!(PackedLinear::new(&[0.0; 8], 2, 4, Some(&[0.0; 3])).is_none());
        assert!(PackedLinear::new(&[], 0, 4, None).is_none());
    }
}
