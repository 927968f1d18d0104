//! A packed f32 matrix product for the CPU inference path: `out = a · W + bias` with W packed
//! once, at load, into column panels that the micro-kernel streams in order.
//!
//! Why not the backend's matmul: a streamed denoising step multiplies 8–40 rows by each
//! weight, where burn's per-call cost (allocation, layout checks, re-packing W every call)
//! outweighs the arithmetic. Packing W once and writing into caller-owned buffers leaves only
//! the arithmetic. A is packed into micro-tiles per product where enough output panels reuse
//! it, and read in place where they are few.
//!
//! Every output element is `bias + Σ_k a[i][k]·W[k][j]`, accumulated in k order by one fused
//! multiply-add per term, whatever the row count, the row's position, the column's panel or
//! the number of threads. So a row's result depends on that row alone: a streamed chunk gets
//! bit for bit what the whole line gets. SIMD width is picked at run time (pulp: AVX-512,
//! AVX2 + FMA, SSE4, NEON or scalar), without `unsafe` here; the width changes how many
//! elements one instruction computes, never the order of an element's terms.

use std::ops::Range;

use pulp::{Arch, Simd, WithSimd};
use rayon::prelude::*;

/// Output columns per packed panel (one AVX-512 vector, two AVX2 ones).
const NR: usize = 16;
/// Accumulator vectors of a micro-tile: enough independent multiply-add chains to cover the
/// FMA units' latency (2 units × 4 cycles), few enough to stay in registers beside the weight
/// vectors and a broadcast (16 on AVX2 and SSE, 32 on AVX-512 and NEON).
const ACCUMULATORS: usize = 12;
/// Most rows of a micro-tile: 12 × 1 vector on AVX-512, 6 × 2 on AVX2, 3 × 4 on SSE / NEON
/// (a last tile of fewer rows has its own kernel, never a one-row loop, whose chain of
/// dependent multiply-adds would run at a fraction of the rate).
const MR: usize = ACCUMULATORS;

/// Rows of a micro-tile when a panel is `v` vectors across.
const fn tile_rows(v: usize) -> usize {
    ACCUMULATORS / v
}
/// Terms of k per block: a panel's block (KC × 16 floats, 16 KiB) stays in L1.
const KC: usize = 256;
/// Multiply-adds above which a product is split across rayon's threads (by panel groups and,
/// for tall products, row blocks).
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
        let (k, n) = (self.k, self.n);
        let m = (a.len() / k).min(out.len() / n);
        let (a, out) = (&a[..m * k], &mut out[..m * n]);
        if m == 0 {
            return;
        }
        // Threads take groups of panels (each reads its share of W once, and a streamed step's
        // few rows still give every thread work), and for tall products blocks of rows too.
        // With one thread, stay on the caller's: handing the work to rayon's only worker and
        // waiting for it costs a wake-up, which on a loaded machine can outlast the product.
        let threads = if m * n * k >= PARALLEL_MACS { rayon::current_num_threads() } else { 1 };
        let panels = n.div_ceil(NR);
        // Groups only for short products: tall ones split by rows, each task over all panels,
        // which keeps A packed and read once per panel.
        let groups = if threads > 1 && m < 4 * threads * MR { (2 * threads).min(panels) } else { 1 };
        // Row blocks: at most MAX_ROW_BLOCK rows (a panel stays in L1 while the block's rows stay
        // in L2), and enough of them for 2 tasks a thread when there are few panel groups.
        let wanted = m.div_ceil(MAX_ROW_BLOCK).max(if threads > 1 { (2 * threads).div_ceil(groups) } else { 1 });
        let block = m.div_ceil(wanted.min(m.div_ceil(MR))).next_multiple_of(MR).min(MAX_ROW_BLOCK);
        let first_panel = |g: usize| g * panels / groups;
        // A in micro-tiles, packed once for every group and thread, where enough panels read
        // each tile to repay the copy; with fewer, the tiles broadcast from A's rows in place.
        let packed = if panels / groups >= PACK_PANELS { pack_tiles(a, k, Arch::new().dispatch(TileRows)) } else { Vec::new() };
        // Each group's segment of every row of `out`, so that groups write side by side.
        let mut segments: Vec<Vec<&mut [f32]>> = (0..groups).map(|_| Vec::with_capacity(m)).collect();
        for row in out.chunks_exact_mut(n) {
            let mut rest = row;
            for (g, segs) in segments.iter_mut().enumerate() {
                let width = (first_panel(g + 1) * NR).min(n) - first_panel(g) * NR;
                let (head, tail) = std::mem::take(&mut rest).split_at_mut(width);
                segs.push(head);
                rest = tail;
            }
        }
        let run = |g: usize, i: usize, out: &mut [&mut [f32]]| {
            let rows = i * block * k..(i * block + out.len()) * k;
            let packed = packed.get(rows.clone());
            Arch::new().dispatch(Rows { w: self, a: &a[rows], packed, out, panels: first_panel(g)..first_panel(g + 1) });
        };
        if threads > 1 {
            segments.par_iter_mut().enumerate().for_each(|(g, segs)| segs.par_chunks_mut(block).enumerate().for_each(|(i, out)| run(g, i, out)));
        } else {
            for (g, segs) in segments.iter_mut().enumerate() {
                segs.chunks_mut(block).enumerate().for_each(|(i, out)| run(g, i, out));
            }
        }
    }
}

/// Panels a thread's group must have for A to be packed: packing costs about as much as
/// one panel's multiply-adds over the same rows (measured on one thread: with 1–4 panels,
/// broadcasting from A's rows in place is 1.3–3.2× faster; from 10 on, packing is).
const PACK_PANELS: usize = 8;

/// Most rows one pass through the panels takes (240 rows of k = 640 are 600 KiB), a multiple
/// of every tile height so that only a block's last tile is short.
const MAX_ROW_BLOCK: usize = 240;

/// A's rows in micro-tiles of `mr` rows (the last as many as are left), each tile [kk][row]
/// over all of k, so a k block of a tile is one contiguous run; empty when `mr` is 0 (no SIMD).
fn pack_tiles(a: &[f32], k: usize, mr: usize) -> Vec<f32> {
    if mr == 0 {
        return Vec::new();
    }
    let mut packed = vec![0.0; a.len()];
    for (src, dst) in a.chunks(mr * k).zip(packed.chunks_mut(mr * k)) {
        let r_n = src.len() / k;
        for (kk, d) in dst.chunks_exact_mut(r_n).enumerate() {
            for (r, v) in d.iter_mut().enumerate() {
                *v = src[r * k + kk];
            }
        }
    }
    packed
}

/// Rows of a micro-tile on this CPU's SIMD width (0 without SIMD lanes that divide a panel).
struct TileRows;

impl WithSimd for TileRows {
    type Output = usize;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> usize {
        match S::F32_LANES {
            16 => tile_rows(1),
            8 => tile_rows(2),
            4 => tile_rows(4),
            _ => 0,
        }
    }
}

/// Rows of the product at some panels: `out[r]` (row r's columns of `panels`) = a[r] · W + bias,
/// with `packed` (if any) the rows in micro-tiles ([`pack_tiles`]).
struct Rows<'a, 'o> {
    w: &'a PackedLinear,
    a: &'a [f32],
    packed: Option<&'a [f32]>,
    out: &'a mut [&'o mut [f32]],
    panels: Range<usize>,
}

impl WithSimd for Rows<'_, '_> {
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

/// Calls [`tile`] for the tile height `r_n` (1..=12), each height its own kernel.
macro_rules! by_rows {
    ($r_n:expr, $simd:expr, $($arg:expr),*) => {
        match $r_n {
            12 => tile::<S, V, 12, _>($simd, $($arg),*),
            11 => tile::<S, V, 11, _>($simd, $($arg),*),
            10 => tile::<S, V, 10, _>($simd, $($arg),*),
            9 => tile::<S, V, 9, _>($simd, $($arg),*),
            8 => tile::<S, V, 8, _>($simd, $($arg),*),
            7 => tile::<S, V, 7, _>($simd, $($arg),*),
            6 => tile::<S, V, 6, _>($simd, $($arg),*),
            5 => tile::<S, V, 5, _>($simd, $($arg),*),
            4 => tile::<S, V, 4, _>($simd, $($arg),*),
            3 => tile::<S, V, 3, _>($simd, $($arg),*),
            2 => tile::<S, V, 2, _>($simd, $($arg),*),
            _ => tile::<S, V, 1, _>($simd, $($arg),*),
        }
    };
}

/// The product in blocks of [`KC`] terms of k (a panel's slice stays in L1), each through every
/// panel in micro-tiles of [`tile_rows`]`(V)` rows (the last tile as many as are left), `V`
/// vectors across.
/// A block continues the multiply-add chain of the one before from the partial sums it stored,
/// so every element gets one chain in k order; the bias is added as the last block stores.
#[inline(always)]
fn rows<S: Simd, const V: usize>(simd: S, job: Rows<'_, '_>) {
    let Rows { w: lin, a, packed, out, panels: range } = job;
    let (k, n) = (lin.k, lin.n);
    let m = a.len() / k;
    let Ok(panels) = bytemuck::try_cast_slice::<f32, S::f32s>(&lin.panels) else { return rows_scalar(Rows { w: lin, a, packed, out, panels: range }) };
    if packed.is_some_and(|p| p.len() != a.len()) {
        return rows_scalar(Rows { w: lin, a, packed, out, panels: range });
    }
    let mr = tile_rows(V);
    for k0 in (0..k).step_by(KC) {
        let kc = KC.min(k - k0);
        let (first, last) = (k0 == 0, k0 + kc == k);
        for p in range.clone() {
            let (w, _) = panels[(p * k + k0) * V..(p * k + k0 + kc) * V].as_chunks::<V>();
            let width = NR.min(n - p * NR);
            let bias = lin.bias.as_deref().filter(|_| last).map(|b| &b[p * NR..p * NR + width]);
            // The panel's columns within each row segment.
            let c = (p - range.start) * NR..(p - range.start) * NR + width;
            for i0 in (0..m).step_by(mr) {
                let r_n = mr.min(m - i0);
                let out = &mut out[i0..];
                let c = c.clone();
                match packed {
                    // The tile's k block: tiles before it are full, so it starts at row i0's offset.
                    Some(packed) => {
                        let xs = Packed(&packed[i0 * k + k0 * r_n..i0 * k + (k0 + kc) * r_n]);
                        by_rows!(r_n, simd, w, xs, first, bias, out, c);
                    }
                    None => {
                        let xs = InPlace { a: &a[i0 * k + k0..], k, kc };
                        by_rows!(r_n, simd, w, xs, first, bias, out, c);
                    }
                }
            }
        }
    }
}

/// Where a micro-tile's k block of A is: packed ([kk][row]) or A's own rows.
trait TileInput: Copy {
    /// `f(w[kk], the tile's R values at kk)` for kk in the block, in k order.
    fn for_each_k<const R: usize, W>(self, w: &[W], f: impl FnMut(&W, [f32; R]));
}

/// A tile's packed block, [kk][R].
#[derive(Clone, Copy)]
struct Packed<'a>(&'a [f32]);

impl TileInput for Packed<'_> {
    #[inline(always)]
    fn for_each_k<const R: usize, W>(self, w: &[W], mut f: impl FnMut(&W, [f32; R])) {
        let (xs, _) = self.0.as_chunks::<R>();
        for (wk, &x) in w.iter().zip(xs) {
            f(wk, x);
        }
    }
}

/// A tile's block read from A's rows in place: row r at `a[r·k..]`, `kc` terms.
#[derive(Clone, Copy)]
struct InPlace<'a> {
    a: &'a [f32],
    k: usize,
    kc: usize,
}

impl TileInput for InPlace<'_> {
    #[inline(always)]
    fn for_each_k<const R: usize, W>(self, w: &[W], mut f: impl FnMut(&W, [f32; R])) {
        let rows: [&[f32]; R] = std::array::from_fn(|r| &self.a[r * self.k..r * self.k + self.kc]);
        for (kk, wk) in w.iter().enumerate().take(self.kc) {
            f(wk, std::array::from_fn(|r| rows[r][kk]));
        }
    }
}

/// One micro-tile of R rows: the first R row segments of `out` at columns `cols`, from one k
/// block of a panel, `w` ([kk] → V vectors), and the tile's rows of A for the block, `xs`.
#[inline(always)]
fn tile<S: Simd, const V: usize, const R: usize, X: TileInput>(simd: S, w: &[[S::f32s; V]], xs: X, first: bool, bias: Option<&[f32]>, out: &mut [&mut [f32]], cols: Range<usize>) {
    let mut acc: [[S::f32s; V]; R] = std::array::from_fn(|r| load::<S, V>(simd, first, &out[r][cols.clone()]));
    xs.for_each_k::<R, _>(w, |wk, x| {
        for (acc_r, &x) in acc.iter_mut().zip(&x) {
            let x = simd.splat_f32s(x);
            for v in 0..V {
                acc_r[v] = simd.mul_add_f32s(x, wk[v], acc_r[v]);
            }
        }
    });
    for (acc_r, row) in acc.iter().zip(out.iter_mut()) {
        store::<S, V>(acc_r, bias, &mut row[cols.clone()]);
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
fn rows_scalar(job: Rows<'_, '_>) {
    let Rows { w: lin, a, out, panels, .. } = job;
    let (k, n) = (lin.k, lin.n);
    for (row, o) in a.chunks_exact(k).zip(out.iter_mut()) {
        for p in panels.clone() {
            let w = &lin.panels[p * k * NR..(p + 1) * k * NR];
            let mut acc = [0.0f32; NR];
            for (kk, &x) in row.iter().enumerate() {
                for (c, acc_c) in acc.iter_mut().enumerate() {
                    *acc_c = x.mul_add(w[kk * NR + c], *acc_c);
                }
            }
            let c0 = (p - panels.start) * NR;
            for (c, s) in acc.iter().enumerate().take(NR.min(n - p * NR)) {
                o[c0 + c] = lin.bias.as_ref().map_or(*s, |b| s + b[p * NR + c]);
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
        // k over one block of KC, so partial sums are stored and resumed; 300 columns pack A's
        // tiles, 40 read them from A in place.
        let k = 300;
        for n in [300, 40] {
            let (a, w) = (data(37 * k, 4), data(k * n, 5));
            let packed = PackedLinear::new(&w, k, n, None).expect("fits");
            let mut whole = vec![0.0; 37 * n];
            packed.forward(&a, &mut whole);
            let want = naive(&a, &w, &vec![0.0; n], k, n);
            assert!(whole.iter().zip(&want).all(|(x, y)| (x - y).abs() <= 1e-5 * (k as f32).sqrt()), "{n} columns");
            // Each row alone, and row ranges that cut the micro-tiles differently.
            for (start, len) in [(0, 1), (5, 1), (3, 7), (10, 27), (36, 1)] {
                let mut part = vec![0.0; len * n];
                packed.forward(&a[start * k..(start + len) * k], &mut part);
                assert_eq!(part, whole[start * n..(start + len) * n], "{n} columns, rows {start}..{}", start + len);
            }
        }
        let n = 300;
        let packed = PackedLinear::new(&data(k * n, 5), k, n, None).expect("fits");
        // A product big enough to run on several threads gives the same bits as one thread.
        let big = data(600 * k, 6);
        let mut threaded = vec![0.0; 600 * n];
        packed.forward(&big, &mut threaded);
        let mut serial = vec![0.0; 600 * n];
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
        pool.install(|| packed.forward(&big, &mut serial));
        assert_eq!(threaded, serial);
        // The same with 40 columns (A read in place, threads split rows and panels).
        let narrow = PackedLinear::new(&data(k * 40, 12), k, 40, None).expect("fits");
        let (mut threaded, mut serial) = (vec![0.0; 600 * 40], vec![0.0; 600 * 40]);
        narrow.forward(&big, &mut threaded);
        pool.install(|| narrow.forward(&big, &mut serial));
        assert_eq!(threaded, serial);
        // A few rows across many panels: threads split the columns.
        let (k, n) = (300, 1100);
        let wide = PackedLinear::new(&data(k * n, 9), k, n, Some(&data(n, 10))).expect("fits");
        let a = data(13 * k, 11);
        let mut threaded = vec![0.0; 13 * n];
        wide.forward(&a, &mut threaded);
        let mut serial = vec![0.0; 13 * n];
        pool.install(|| wide.forward(&a, &mut serial));
        assert_eq!(threaded, serial);
        let mut row = vec![0.0; n];
        wide.forward(&a[12 * k..], &mut row);
        assert_eq!(row, threaded[12 * n..]);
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
