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

use std::cell::RefCell;
use std::ops::Range;

use pulp::{Arch, Simd, WithSimd};
use rayon::prelude::*;

use crate::kernels::gelu_tanh_scalar;

/// Output columns per packed panel (two AVX-512 vectors, four AVX2 ones).
const NR: usize = 32;
/// Columns a micro-tile covers below AVX-512 (and on a panel's narrow last half): one AVX-512
/// vector, two AVX2 ones, four SSE / NEON ones.
const HALF: usize = NR / 2;
/// Accumulator vectors of a half-panel micro-tile: enough independent multiply-add chains to
/// cover the FMA units' latency (2 units × 4 cycles), few enough to stay in registers beside
/// the weight vectors and a broadcast (16 on AVX2 and SSE). AVX-512's 32 registers hold a
/// whole panel's tile, 12 rows × 2 vectors: each broadcast of A then feeds two multiply-adds,
/// 14 loads per 24 of them instead of 13 per 12, which is what kept the kernel off its peak.
const ACCUMULATORS: usize = 12;
/// Most rows of a micro-tile: 12 on AVX-512 (× 2 vectors, or × 1 on a narrow half), 6 × 2
/// vectors on AVX2, 3 × 4 on SSE / NEON (a last tile of fewer rows has its own kernel, never
/// a one-row loop, whose chain of dependent multiply-adds would run at a fraction of the rate).
const MR: usize = ACCUMULATORS;

/// Rows of a micro-tile when a half panel is `v` vectors across.
const fn tile_rows(v: usize) -> usize {
    ACCUMULATORS / v
}
/// Most terms of k per block (k is cut into equal blocks of at most this). A panel's block
/// outgrows L1, yet measured on one thread (best of 12 s interleaved, AVX-512), the paper's
/// [400, 1280] × [1280, 5120] and [400, 5120] × [5120, 1280] ran at 39 / 49 GFLOP/s with
/// blocks of 128, 51 / 55 with 256, 60 / 64 with 512 and 66 / 69 with 1024: fewer blocks
/// store and reload fewer partial sums, and the prefetcher keeps a panel's stream ahead.
const KC: usize = 1024;
/// Tall products with at least this many times more columns than rows (a weight at least
/// twice A's size) split by panel groups: a row block streams all of its group's W past its
/// rows, so W is read from cache once per row block and A once per group. Median GFLOP/s on
/// two threads (probe outside the repo, 25 interleaved runs, 2-vCPU AMD EPYC with 512 KiB of
/// L2 a core), rows only → groups: [200, 160] × [160, 4160] 159 → 179, [800, 160] ×
/// [160, 4160] 149 → 168, [1600, 160] × [160, 4160] 148 → 167, [200, 160] × [160, 640]
/// 158 → 166; below the ratio groups measured no faster.
const WIDE: usize = 2;
/// Multiply-adds above which a product is split across rayon's threads (by panel groups and,
/// for tall products, row blocks).
const PARALLEL_MACS: usize = 1 << 22;

/// How a packed weight holds its values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WeightPrecision {
    /// As trained.
    #[default]
    F32,
    /// Rounded to bf16 (to nearest, ties to even): half the bytes to stream, widened to f32 in
    /// registers (a shift or a mask per vector), summed in f32 as before. For steps whose
    /// weights stream from memory rather than cache; an opt-in, never a default.
    Bf16,
}

/// A linear layer's weight `[k, n]` and optional bias `[n]`, packed as ⌈n/32⌉ panels of `[k][32]` (zero past
/// column n). In bf16 a panel's 32 values at one kk are 16 words, each two bf16 values
/// (see [`PackedLinear::to_precision`]).
#[derive(Debug, Clone)]
pub struct PackedLinear {
    k: usize,
    n: usize,
    panels: Aligned,
    /// 0: f32 panels; else bf16 panels laid out for SIMD vectors of this many f32 lanes.
    bf16_lanes: usize,
    bias: Option<Vec<f32>>,
    /// Applied to each output as its last k block is stored.
    epilogue: Epilogue,
}

/// An element-wise function a product applies to its outputs while they are still in L1, in
/// place of a pass over the whole output after it (and on every thread the product uses).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Epilogue {
    /// Outputs as summed (plus bias).
    None,
    /// [`gelu_tanh_scalar`] of each: the MLP's first layer.
    GeluTanh,
}

impl PackedLinear {
    /// This weight with `epilogue` applied to every output (bit for bit the function of what
    /// [`forward`](Self::forward) gave without it).
    pub(crate) fn with_epilogue(self, epilogue: Epilogue) -> Self {
        Self { epilogue, ..self }
    }

    /// Columns per panel: [`forward_columns`](Self::forward_columns) ranges start on a multiple.
    pub(crate) const PANEL: usize = NR;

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
        let mut packed = Self::empty();
        packed.refill_rows(k, n, row).then_some(packed)
    }

    /// A [k, n] weight without a bias from its columns, `column(j)` of length ≥ k (keys, for
    /// scores q · kᵀ; attention grows its keys' packing with `push_columns`).
    pub fn from_columns<'a>(k: usize, n: usize, column: impl Fn(usize) -> &'a [f32]) -> Option<Self> {
        let mut packed = Self::empty();
        packed.refill_columns(k, n, column).then_some(packed)
    }

    /// No weight yet: for [`refill_rows`](Self::refill_rows) and
    /// [`refill_columns`](Self::refill_columns).
    pub(crate) fn empty() -> Self {
        Self { k: 0, n: 0, panels: Aligned::zeros(0), bf16_lanes: 0, bias: None, epilogue: Epilogue::None }
    }

    /// [`from_rows`](Self::from_rows) into this weight's buffer, which is kept when large
    /// enough (attention packs a tile's values this way, with no allocation per tile). False,
    /// and a weight not to be used, where a row is short or a size is 0.
    pub(crate) fn refill_rows<'a>(&mut self, k: usize, n: usize, row: impl Fn(usize) -> &'a [f32]) -> bool {
        let Some(dst) = self.reshape(k, n) else { return false };
        for kk in 0..k {
            let Some(src) = row(kk).get(..n) else { return false };
            for (p, cols) in src.chunks(NR).enumerate() {
                dst[(p * k + kk) * NR..(p * k + kk) * NR + cols.len()].copy_from_slice(cols);
            }
        }
        true
    }

    /// [`from_columns`](Self::from_columns) into this weight's buffer, as
    /// [`refill_rows`](Self::refill_rows).
    pub(crate) fn refill_columns<'a>(&mut self, k: usize, n: usize, column: impl Fn(usize) -> &'a [f32]) -> bool {
        self.n = 0;
        n > 0 && self.push_columns(k, n, column)
    }

    /// Appends `new` columns, `column(j)` of length ≥ k for j in 0..new, after the ones held,
    /// which keep their place: attention's keys, packed once as a line streams in rather than
    /// again for every chunk. False (and a weight not to be used) where a column is short, k
    /// is 0 or differs from the held columns'.
    pub(crate) fn push_columns<'a>(&mut self, k: usize, new: usize, column: impl Fn(usize) -> &'a [f32]) -> bool {
        if k == 0 || (self.n > 0 && (k != self.k || self.bf16_lanes != 0)) {
            return false;
        }
        self.bf16_lanes = 0;
        let (old, n) = (self.n, self.n + new);
        let (had, len) = (old.div_ceil(NR) * k * NR, n.div_ceil(NR) * k * NR);
        if self.panels.capacity() < len {
            // Twice what is needed: a line's keys grow a chunk at a time.
            let mut grown = Aligned::zeros(len.max(2 * had));
            grown.get_mut()[..had].copy_from_slice(&self.panels.get()[..had]);
            self.panels = grown;
        }
        self.panels.resize(len);
        (self.k, self.n, self.bias, self.epilogue) = (k, n, None, Epilogue::None);
        let dst = self.panels.get_mut();
        // New panels may hold what dropped ones left: columns past n must read zero.
        dst[had..].fill(0.0);
        for j in 0..new {
            let (p, c) = ((old + j) / NR, (old + j) % NR);
            let Some(src) = column(j).get(..k) else { return false };
            for (kk, &v) in src.iter().enumerate() {
                dst[(p * k + kk) * NR + c] = v;
            }
        }
        true
    }

    /// Drops the first `panels` panels (their 32 columns each; all columns if fewer are held),
    /// moving the rest to the front.
    pub(crate) fn drop_panels(&mut self, panels: usize) {
        let d = panels.min(self.n.div_ceil(NR));
        if d == 0 {
            return;
        }
        let per = self.k * self.slots();
        let len = self.n.div_ceil(NR) * per;
        self.panels.get_mut().copy_within(d * per..len, 0);
        self.panels.resize(len - d * per);
        self.n = self.n.saturating_sub(d * NR);
    }

    /// Makes this a bias-free [k, n] weight over its own buffer and returns the panels to fill.
    /// Every value the fill does not write is zero: only the last panel has such values (its
    /// columns past n), so only it is cleared.
    fn reshape(&mut self, k: usize, n: usize) -> Option<&mut [f32]> {
        if k == 0 || n == 0 {
            return None;
        }
        let len = n.div_ceil(NR).checked_mul(k * NR)?;
        self.panels.resize(len);
        (self.k, self.n, self.bias, self.epilogue, self.bf16_lanes) = (k, n, None, Epilogue::None, 0);
        let dst = self.panels.get_mut();
        dst[len - k * NR..].fill(0.0);
        Some(dst)
    }

    /// 4-byte slots a panel takes per kk: 32 f32 values, or 16 words of two bf16 each.
    fn slots(&self) -> usize {
        if self.bf16_lanes == 0 { NR } else { NR / 2 }
    }

    /// How this weight holds its values.
    pub fn precision(&self) -> WeightPrecision {
        if self.bf16_lanes == 0 { WeightPrecision::F32 } else { WeightPrecision::Bf16 }
    }

    /// This weight in `precision` (itself where it already is, or where this CPU has no SIMD
    /// lanes that divide a panel: bf16 then stays f32).
    pub fn to_precision(&self, precision: WeightPrecision) -> Self {
        match precision {
            WeightPrecision::F32 if self.bf16_lanes != 0 => self.widened(),
            WeightPrecision::Bf16 if self.bf16_lanes == 0 => self.to_bf16(Widest.run(Lanes)),
            _ => self.clone(),
        }
    }

    /// The weight's values rounded to bf16, laid out for SIMD vectors of `lanes` f32 (4, 8 or
    /// 16; a copy as it is otherwise): at each kk of a panel, the 4-byte word `q·lanes + l` holds
    /// column `2q·lanes + l` in its low half and `(2q + 1)·lanes + l` in its high half, so one
    /// vector load gives f32 vectors 2q and 2q + 1 by a shift and a mask. The bias stays f32.
    fn to_bf16(&self, lanes: usize) -> Self {
        if self.bf16_lanes != 0 || !matches!(lanes, 4 | 8 | 16) {
            return self.clone();
        }
        let (k, slots) = (self.k, NR / 2);
        let src = self.panels.get();
        let panels = src.len() / (k * NR).max(1);
        let mut dst = Aligned::zeros(panels * k * slots);
        for (from, to) in src.chunks_exact(NR).zip(dst.get_mut().chunks_exact_mut(slots)) {
            let mut words = [0u32; NR / 2];
            for (c, &v) in from.iter().enumerate() {
                let (j, l) = (c / lanes, c % lanes);
                words[(j / 2) * lanes + l] |= u32::from(bf16_bits(v)) << if j % 2 == 1 { 16 } else { 0 };
            }
            for (t, w) in to.iter_mut().zip(words) {
                *t = f32::from_bits(w);
            }
        }
        Self { k, n: self.n, panels: dst, bf16_lanes: lanes, bias: self.bias.clone(), epilogue: self.epilogue }
    }

    /// A bf16 weight's values as f32 panels (exactly the bf16 values).
    fn widened(&self) -> Self {
        let mut out = Aligned::zeros(self.n.div_ceil(NR) * self.k * NR);
        for (i, v) in out.get_mut().iter_mut().enumerate() {
            let (p, kk, c) = (i / (self.k * NR), i / NR % self.k, i % NR);
            *v = self.value(p, kk, c);
        }
        Self { k: self.k, n: self.n, panels: out, bf16_lanes: 0, bias: self.bias.clone(), epilogue: self.epilogue }
    }

    /// W[kk][32p + c] as the kernel reads it.
    fn value(&self, p: usize, kk: usize, c: usize) -> f32 {
        let panels = self.panels.get();
        match self.bf16_lanes {
            0 => panels[(p * self.k + kk) * NR + c],
            lanes => {
                let (j, l) = (c / lanes, c % lanes);
                let w = panels[(p * self.k + kk) * (NR / 2) + (j / 2) * lanes + l].to_bits();
                f32::from_bits(if j % 2 == 1 { w & 0xFFFF_0000 } else { w << 16 })
            }
        }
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
        self.forward_on(Widest, a, out);
    }

    /// Columns `cols` of [`forward`](Self::forward)'s product, on the caller's thread:
    /// `out[i]` = (a[i] · W + bias)[cols], [m, cols.len()]. `cols.start` must be on a panel
    /// boundary (a multiple of 32) and `cols.end` ≤ n; false (and `out` untouched) otherwise.
    /// Each value is the one `forward` gives, bit for bit. Attention packs a step's keys once
    /// and takes each query tile's keys as such a range.
    pub(crate) fn forward_columns(&self, a: &[f32], cols: Range<usize>, out: &mut [f32]) -> bool {
        self.forward_columns_on(Widest, a, cols, out)
    }

    fn forward_columns_on(&self, isa: impl Isa, a: &[f32], cols: Range<usize>, out: &mut [f32]) -> bool {
        let (k, w) = (self.k, cols.len());
        if k == 0 || w == 0 || !cols.start.is_multiple_of(NR) || cols.end > self.n {
            return false;
        }
        let m = (a.len() / k).min(out.len() / w);
        let a = &a[..m * k];
        let mut rows: Vec<&mut [f32]> = out[..m * w].chunks_exact_mut(w).collect();
        let mr = if w >= PACK_COLUMNS { isa.run(TileRows) } else { 0 };
        with_pack_buffer(if mr > 0 { a.len() } else { 0 }, |packed| {
            pack_tiles(a, k, mr, m, packed);
            run_rows(
                isa,
                Rows {
                    w: self,
                    a,
                    packed: packed.get(..a.len()).filter(|_| mr > 0),
                    out: &mut rows,
                    panels: cols.start / NR..cols.end.div_ceil(NR),
                    n: cols.end,
                },
            );
        });
        true
    }

    /// [`forward`](Self::forward) on the SIMD width `isa` picks (tests run every width).
    fn forward_on(&self, isa: impl Isa, a: &[f32], out: &mut [f32]) {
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
        // Groups for short products and wide ones ([`WIDE`]); other tall products split by
        // rows, each task over all panels, which keeps A packed and read once per panel.
        let groups = if threads > 1 && (m < 4 * threads * MR || n >= WIDE * m) { (2 * threads).min(panels) } else { 1 };
        // Row blocks: at most MAX_ROW_BLOCK rows (the block's packed rows stay in L2 while the
        // panels stream past).
        let block = if threads > 1 && groups == 1 {
            row_block(m, k * n, threads)
        } else {
            // Enough blocks for 2 tasks a thread when there are few panel groups.
            let wanted = m.div_ceil(MAX_ROW_BLOCK).max(if threads > 1 { (2 * threads).div_ceil(groups) } else { 1 });
            m.div_ceil(wanted.min(m.div_ceil(MR))).next_multiple_of(MR).min(MAX_ROW_BLOCK)
        };
        // A in micro-tiles, packed once for every group and thread, where enough panels read
        // each tile to repay the copy; with fewer, the tiles broadcast from A's rows in place.
        let mr = if n / groups >= PACK_COLUMNS { isa.run(TileRows) } else { 0 };
        with_pack_buffer(if mr > 0 { a.len() } else { 0 }, |packed| {
            pack_tiles(a, k, mr, block, packed);
            self.run_tasks(isa, a, packed, out, Split { threads, groups, block });
        });
    }

    /// The product's tasks as `split` cuts them; `packed` is A in micro-tiles, or empty (tiles
    /// read A in place).
    fn run_tasks(&self, isa: impl Isa, a: &[f32], packed: &[f32], out: &mut [f32], split: Split) {
        let Split { threads, groups, block } = split;
        let (k, n) = (self.k, self.n);
        let m = a.len() / k;
        let panels = n.div_ceil(NR);
        let first_panel = |g: usize| g * panels / groups;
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
            run_rows(isa, Rows { w: self, a: &a[rows], packed, out, panels: first_panel(g)..first_panel(g + 1), n });
        };
        if threads > 1 {
            segments
                .par_iter_mut()
                .enumerate()
                .for_each(|(g, segs)| segs.par_chunks_mut(block).enumerate().for_each(|(i, out)| run(g, i, out)));
        } else {
            for (g, segs) in segments.iter_mut().enumerate() {
                segs.chunks_mut(block).enumerate().for_each(|(i, out)| run(g, i, out));
            }
        }
    }
}

/// How a product is cut into tasks: `groups` groups of panels × blocks of `block` rows, run on
/// `threads` threads.
#[derive(Clone, Copy)]
struct Split {
    threads: usize,
    groups: usize,
    block: usize,
}

/// Where a product's SIMD width comes from.
trait Isa: Copy + Send + Sync {
    fn run<Op: WithSimd>(self, op: Op) -> Op::Output;
}

/// The widest SIMD this CPU has, detected at run time.
#[derive(Clone, Copy)]
struct Widest;

impl Isa for Widest {
    #[inline(always)]
    fn run<Op: WithSimd>(self, op: Op) -> Op::Output {
        Arch::new().dispatch(op)
    }
}

/// Weights below this many values (4 MiB) are re-read from cache cheaply enough for row
/// blocks of two micro-tiles.
const SMALL_WEIGHT: usize = 1 << 20;

/// Rows per task of a product split by rows only, on `threads` threads: whole micro-tiles.
/// Before, 4 equal blocks of ceil(m / 4) rows left 200 rows as 60 + 60 + 60 + 20, one thread
/// doing 120. Median GFLOP/s (probe outside the repo, 2 threads, 30 interleaved runs), before →
/// after: blocks of 24 rows for small weights, [200, 160] × [160, 4160] 73.5 → 94.0,
/// [200, 160] × [160, 640] 73.2 → 83.5 (at 400 rows within noise: [400, 512] × [512, 1536]
/// 92.8 → 92.3, [400, 256] × [256, 1024] 91.2 → 89.2); one block of 204 rows a thread for
/// larger ones, [400, 512] × [512, 2048] 90.7 → 98.2, [400, 1280] × [1280, 5120] 84.9 → 90.7.
fn row_block(m: usize, weight: usize, threads: usize) -> usize {
    let tiles = m.div_ceil(MR);
    let per_block = if weight < SMALL_WEIGHT {
        // Small weights: tasks of two tiles, which the threads take as they come free.
        2
    } else {
        let blocks = threads * tiles.div_ceil(threads * (MAX_ROW_BLOCK / MR));
        tiles.div_ceil(blocks)
    };
    per_block * MR
}

/// Columns a thread's group must have for A to be packed: packing costs about as much as a
/// few columns' multiply-adds over the same rows. Measured on one thread (best of 6 s
/// interleaved, AVX-512, GFLOP/s packed / in place): [16, 160] × [160, 16] 16 / 35, × [160, 40]
/// 27 / 30, × [160, 64] 40 / 30, × [160, 96] 46 / 36, [200, 160] × [160, 64] 43 / 34, and from
/// 640 columns on packing is 1.4–2.3× faster.
const PACK_COLUMNS: usize = 64;

/// Most rows one pass through the panels takes, a multiple of every tile height so that only a
/// block's last tile is short. 240 rows of a 1024-term k block are 960 KiB, yet on the paper's
/// products 120-row blocks measured no faster (one and two threads, AVX-512 with 1 MiB of L2).
const MAX_ROW_BLOCK: usize = 240;

/// The micro-tiles of `m` rows as (first row, rows): `mr` rows each, except that a short last
/// tile (at most `mr / 2` rows) evens out with the full one before it. A tile of r rows keeps
/// 2r multiply-add chains in flight (r on a narrow half panel), too few below 8 to hide the FMA latency:
/// single-threaded on AVX2, [m, 160] × [160, 4160] took 93 µs at 6 rows, 145–149 at 8 (6 + 2) and
/// 156–158 at 10 (6 + 4). Which tile a row falls in never changes its bits.
fn tiles(m: usize, mr: usize) -> impl Iterator<Item = (usize, usize)> {
    let mr = mr.max(1);
    let rem = m % mr;
    let even = m > mr && rem > 0 && rem <= mr / 2;
    let full = if even { m / mr - 1 } else { m / mr };
    let tail = if even { [(mr + rem).div_ceil(2), (mr + rem) / 2] } else { [rem, 0] };
    let tail_rows =
        (0..2).filter(move |&i| tail[i] > 0).map(move |i| (full * mr + if i == 1 { tail[0] } else { 0 }, tail[i]));
    (0..full).map(move |i| (i * mr, mr)).chain(tail_rows)
}

/// A's rows into `packed` in micro-tiles ([`tiles`] of `mr` rows within each block of `block`
/// rows, as [`rows`] walks them), each tile [kk][row] over all of k, so a k block of a tile is
/// one contiguous run; nothing when `mr` is 0 (not packed, or no SIMD).
fn pack_tiles(a: &[f32], k: usize, mr: usize, block: usize, packed: &mut [f32]) {
    if mr == 0 || k == 0 {
        return;
    }
    for (a, packed) in a.chunks(block.max(1) * k).zip(packed.chunks_mut(block.max(1) * k)) {
        for (i0, r_n) in tiles(a.len() / k, mr) {
            let (src, dst) = (&a[i0 * k..(i0 + r_n) * k], &mut packed[i0 * k..(i0 + r_n) * k]);
            match r_n {
                12 => pack_tile::<12>(src, k, dst),
                6 => pack_tile::<6>(src, k, dst),
                3 => pack_tile::<3>(src, k, dst),
                _ => {
                    for (kk, d) in dst.chunks_exact_mut(r_n).enumerate() {
                        for (r, v) in d.iter_mut().enumerate() {
                            *v = src[r * k + kk];
                        }
                    }
                }
            }
        }
    }
}

/// One full tile of `MR` rows: with the row count known, the rows' slices are checked once
/// and each k step fills one fixed-size group (measured alone: 1.2–1.9× the general loop's rate).
#[inline(always)]
fn pack_tile<const MR: usize>(src: &[f32], k: usize, dst: &mut [f32]) {
    let rows: [&[f32]; MR] = std::array::from_fn(|r| &src[r * k..(r + 1) * k]);
    for (kk, d) in dst.chunks_exact_mut(MR).enumerate() {
        let Ok(d) = <&mut [f32; MR]>::try_from(d) else { continue };
        for r in 0..MR {
            d[r] = rows[r][kk];
        }
    }
}

/// `f` on `len` floats of this thread's packing buffer, kept between products: a fresh
/// buffer per product cost a zeroed allocation and, at the paper's size (up to 8 MB), its page
/// faults. The buffer grows to the largest A this thread packs and lives as long as the thread.
/// A product that starts while another on the same thread holds the buffer (rayon runs other
/// tasks while a thread waits) gets a buffer of its own.
fn with_pack_buffer<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    thread_local! {
        static BUFFER: RefCell<Aligned> = RefCell::new(Aligned::zeros(0));
    }
    if len == 0 {
        return f(&mut []);
    }
    BUFFER.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buffer) => {
            if buffer.len < len {
                *buffer = Aligned::zeros(len);
            }
            f(&mut buffer.get_mut()[..len])
        }
        Err(_) => f(Aligned::zeros(len).get_mut()),
    })
}

/// The bf16 value nearest `v` (ties to even), as its 16 bits: f32's top half, rounded. NaN
/// stays NaN.
fn bf16_bits(v: f32) -> u16 {
    let b = v.to_bits();
    if v.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

/// f32 lanes of this CPU's SIMD vectors where they divide a panel (4, 8 or 16), else 0.
struct Lanes;

impl WithSimd for Lanes {
    type Output = usize;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> usize {
        if matches!(S::F32_LANES, 4 | 8 | 16) { S::F32_LANES } else { 0 }
    }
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
    /// Columns before this one exist (W's n, or the end of [`PackedLinear::forward_columns`]'s
    /// range): the last panel's width.
    n: usize,
}

impl WithSimd for Rows<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        match (S::F32_LANES, self.w.bf16_lanes) {
            (16, 0) => rows::<S, F32s<2>, 1>(simd, self),
            (8, 0) => rows::<S, F32s<4>, 2>(simd, self),
            (4, 0) => rows::<S, F32s<8>, 4>(simd, self),
            _ => rows_scalar(self),
        }
    }
}

/// [`Rows`] of a bf16 weight: its own SIMD function, so the f32 kernels' stays as it was.
struct Bf16Rows<'a, 'o>(Rows<'a, 'o>);

impl WithSimd for Bf16Rows<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        // A bf16 panel is laid out for one width; another width (tests) takes the scalar path.
        match (S::F32_LANES, self.0.w.bf16_lanes) {
            (16, 16) => rows::<S, Bf16s<1>, 1>(simd, self.0),
            (8, 8) => rows::<S, Bf16s<2>, 2>(simd, self.0),
            (4, 4) => rows::<S, Bf16s<4>, 4>(simd, self.0),
            _ => rows_scalar(self.0),
        }
    }
}

/// `job` on `isa`'s SIMD width, through the kernel of its weight's precision.
fn run_rows(isa: impl Isa, job: Rows<'_, '_>) {
    if job.w.bf16_lanes == 0 { isa.run(job) } else { isa.run(Bf16Rows(job)) }
}

/// How a micro-tile reads a panel's values at one kk as f32 vectors.
trait Panel<S: Simd> {
    /// One kk of a panel.
    type K: Copy;
    /// Whether a vector takes work to make (then a tile makes each once per kk, for all rows).
    const WIDENED: bool;
    /// The panels of `buf` (a weight's slots), one `K` per kk; `None` if misaligned.
    fn cast(buf: &[f32]) -> Option<&[Self::K]>;
    /// The panel's f32 vector `j` (columns j·lanes..) at this kk.
    fn vector(simd: S, wk: &Self::K, j: usize) -> S::f32s;
}

/// f32 panels, `VP` vectors across.
struct F32s<const VP: usize>;

impl<S: Simd, const VP: usize> Panel<S> for F32s<VP> {
    type K = [S::f32s; VP];
    const WIDENED: bool = false;

    #[inline(always)]
    fn cast(buf: &[f32]) -> Option<&[Self::K]> {
        Some(bytemuck::try_cast_slice::<f32, S::f32s>(buf).ok()?.as_chunks::<VP>().0)
    }

    #[inline(always)]
    fn vector(_: S, wk: &Self::K, j: usize) -> S::f32s {
        wk[j]
    }
}

/// bf16 panels, `WP` word vectors across (each two f32 vectors: [`PackedLinear::to_bf16`]).
struct Bf16s<const WP: usize>;

impl<S: Simd, const WP: usize> Panel<S> for Bf16s<WP> {
    type K = [S::u32s; WP];
    const WIDENED: bool = true;

    #[inline(always)]
    fn cast(buf: &[f32]) -> Option<&[Self::K]> {
        Some(bytemuck::try_cast_slice::<f32, S::u32s>(buf).ok()?.as_chunks::<WP>().0)
    }

    #[inline(always)]
    fn vector(simd: S, wk: &Self::K, j: usize) -> S::f32s {
        let w = wk[j / 2];
        // bf16 is f32's top half: the low value moves up, the high one keeps its place.
        let bits = if j.is_multiple_of(2) {
            simd.wrapping_dyn_shl_u32s(w, simd.splat_u32s(16))
        } else {
            simd.and_u32s(w, simd.splat_u32s(0xFFFF_0000))
        };
        simd.transmute_f32s_u32s(bits)
    }
}

/// Calls [`tile`] `<S, D, $v, $second, height>` for the tile height `r_n` (1..=12), each
/// height its own kernel.
macro_rules! by_rows {
    ($v:expr, $second:expr, $r_n:expr, $($arg:expr),*) => {
        match $r_n {
            12 => tile::<S, D, { $v }, { $second }, 12, _>($($arg),*),
            11 => tile::<S, D, { $v }, { $second }, 11, _>($($arg),*),
            10 => tile::<S, D, { $v }, { $second }, 10, _>($($arg),*),
            9 => tile::<S, D, { $v }, { $second }, 9, _>($($arg),*),
            8 => tile::<S, D, { $v }, { $second }, 8, _>($($arg),*),
            7 => tile::<S, D, { $v }, { $second }, 7, _>($($arg),*),
            6 => tile::<S, D, { $v }, { $second }, 6, _>($($arg),*),
            5 => tile::<S, D, { $v }, { $second }, 5, _>($($arg),*),
            4 => tile::<S, D, { $v }, { $second }, 4, _>($($arg),*),
            3 => tile::<S, D, { $v }, { $second }, 3, _>($($arg),*),
            2 => tile::<S, D, { $v }, { $second }, 2, _>($($arg),*),
            _ => tile::<S, D, { $v }, { $second }, 1, _>($($arg),*),
        }
    };
}

/// The product in equal blocks of at most [`KC`] terms of k, each through every panel (`VP`
/// vectors across) in micro-tiles of [`tile_rows`]`(V)` rows (the last tile as many as are
/// left), `V` vectors (a half panel) across. On AVX-512 a tile spans the whole panel where its second half has
/// columns.
/// A block continues the multiply-add chain of the one before from the partial sums it stored,
/// so every element gets one chain in k order; the bias is added as the last block stores.
#[inline(always)]
fn rows<S: Simd, D: Panel<S>, const V: usize>(simd: S, job: Rows<'_, '_>) {
    let Rows { w: lin, a, packed, out, panels: range, n } = job;
    let k = lin.k;
    let m = a.len() / k;
    let Some(panels) = D::cast(lin.panels.get()) else {
        return rows_scalar(Rows { w: lin, a, packed, out, panels: range, n });
    };
    if packed.is_some_and(|p| p.len() != a.len()) {
        return rows_scalar(Rows { w: lin, a, packed, out, panels: range, n });
    }
    let mr = tile_rows(V);
    // AVX-512: a panel is two vectors, a half one, and a tile may span the whole panel.
    let whole = V == 1;
    let block = k.div_ceil(k.div_ceil(KC));
    for k0 in (0..k).step_by(block) {
        let kc = block.min(k - k0);
        let (first, last) = (k0 == 0, k0 + kc == k);
        for p in range.clone() {
            let w = &panels[p * k + k0..p * k + k0 + kc];
            let width = NR.min(n - p * NR);
            // The panel's columns within each row segment, and the bias, from column `from`.
            let c0 = (p - range.start) * NR;
            let cols = |from: usize| c0 + from..c0 + width;
            let bias = |from: usize| lin.bias.as_deref().filter(|_| last).map(|b| &b[p * NR + from..p * NR + width]);
            for (i0, r_n) in tiles(m, mr) {
                let out = &mut out[i0..];
                macro_rules! halves {
                    ($xs:expr) => {{
                        let xs = $xs;
                        if whole && width > HALF {
                            by_rows!(2, false, r_n, simd, w, xs, first, bias(0), &mut *out, cols(0));
                        } else {
                            by_rows!(
                                V,
                                false,
                                r_n,
                                simd,
                                w,
                                xs,
                                first,
                                bias(0),
                                &mut *out,
                                cols(0).start..cols(0).end.min(c0 + HALF)
                            );
                            if width > HALF && !whole {
                                by_rows!(V, true, r_n, simd, w, xs, first, bias(HALF), &mut *out, cols(HALF));
                            }
                        }
                    }};
                }
                match packed {
                    // The tile's k block: its rows are packed from row i0's offset, [kk][r_n].
                    Some(packed) => halves!(Packed(&packed[i0 * k + k0 * r_n..i0 * k + (k0 + kc) * r_n])),
                    None => halves!(InPlace { a: &a[i0 * k + k0..], k, kc }),
                }
                if last && lin.epilogue == Epilogue::GeluTanh {
                    out[..r_n]
                        .iter_mut()
                        .for_each(|row| row[cols(0)].iter_mut().for_each(|v| *v = gelu_tanh_scalar(*v)));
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
        // Loops rather than `array::from_fn` (see `tile`).
        let mut rows: [&[f32]; R] = [&[]; R];
        for (r, row) in rows.iter_mut().enumerate() {
            *row = &self.a[r * self.k..r * self.k + self.kc];
        }
        for (kk, wk) in w.iter().enumerate().take(self.kc) {
            let mut x = [0.0; R];
            for (x, row) in x.iter_mut().zip(&rows) {
                *x = row[kk];
            }
            f(wk, x);
        }
    }
}

/// One micro-tile of R rows: the first R row segments of `out` at columns `cols`, from one k
/// block of a panel, `w` ([kk] → the panel's vectors as `D` reads them, of which the tile
/// takes V: the first, or the second half's with `SECOND`), and the tile's rows of A for the block, `xs`.
// The widened branch indexes its V vectors like the f32 branch (which needs `o + v`); V is const
// and the loops unroll. (An allow on the loop itself is not seen inside the closure.)
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn tile<S: Simd, D: Panel<S>, const V: usize, const SECOND: bool, const R: usize, X: TileInput>(
    simd: S,
    w: &[D::K],
    xs: X,
    first: bool,
    bias: Option<&[f32]>,
    out: &mut [&mut [f32]],
    cols: Range<usize>,
) {
    let o = if SECOND { V } else { 0 };
    // Plain loops, not `array::from_fn`: its closure was not inlined into the SIMD context, and
    // a call per row (each with a vzeroupper) took 15 % of a k = 160 product's time.
    let mut acc = [[simd.splat_f32s(0.0); V]; R];
    if !first {
        for (acc_r, row) in acc.iter_mut().zip(out.iter()) {
            load::<S, V>(simd, &row[cols.clone()], acc_r);
        }
    }
    xs.for_each_k::<R, _>(w, |wk, x| {
        if D::WIDENED {
            // The tile's weight vectors at this kk, widened once for all its rows.
            let mut wv = [simd.splat_f32s(0.0); V];
            for (v, wv) in wv.iter_mut().enumerate() {
                *wv = D::vector(simd, wk, o + v);
            }
            for (acc_r, &x) in acc.iter_mut().zip(&x) {
                let x = simd.splat_f32s(x);
                for v in 0..V {
                    acc_r[v] = simd.mul_add_f32s(x, wv[v], acc_r[v]);
                }
            }
        } else {
            // f32 vectors read where they are used, which leaves them to the multiply-adds'
            // memory operands and the registers to the accumulators.
            for (acc_r, &x) in acc.iter_mut().zip(&x) {
                let x = simd.splat_f32s(x);
                for v in 0..V {
                    acc_r[v] = simd.mul_add_f32s(x, D::vector(simd, wk, o + v), acc_r[v]);
                }
            }
        }
    });
    for (acc_r, row) in acc.iter().zip(out.iter_mut()) {
        store::<S, V>(simd, acc_r, bias, &mut row[cols.clone()]);
    }
}

/// The partial sums an earlier k block stored in `out`.
#[inline(always)]
fn load<S: Simd, const V: usize>(simd: S, out: &[f32], acc: &mut [S::f32s; V]) {
    for (v, a) in acc.iter_mut().enumerate() {
        *a = read::<S>(simd, out.get(v * S::F32_LANES..).unwrap_or_default());
    }
}

/// Stores a tile row's sums, with the bias (if any) added when the chain is complete.
#[inline(always)]
fn store<S: Simd, const V: usize>(simd: S, acc: &[S::f32s; V], bias: Option<&[f32]>, out: &mut [f32]) {
    for (v, &sum) in acc.iter().enumerate() {
        let from = v * S::F32_LANES;
        let Some(out) = out.get_mut(from..) else { break };
        let sum = match bias.and_then(|b| b.get(from..)) {
            Some(bias) => simd.add_f32s(sum, read::<S>(simd, bias)),
            None => sum,
        };
        match out.get_mut(..S::F32_LANES) {
            Some(full) => full.copy_from_slice(bytemuck::cast_slice(std::slice::from_ref(&sum))),
            None => simd.partial_store_f32s(out, sum),
        }
    }
}

/// One vector from the front of `xs`: a plain load where it holds a whole vector (pulp's
/// masked load is a call), masked past the end of a narrow panel.
#[inline(always)]
fn read<S: Simd>(simd: S, xs: &[f32]) -> S::f32s {
    match xs.get(..S::F32_LANES) {
        Some(full) => bytemuck::pod_read_unaligned(bytemuck::cast_slice(full)),
        None => simd.partial_load_f32s(xs),
    }
}

/// Without SIMD lanes that divide a panel: the same sums with `f32::mul_add`.
fn rows_scalar(job: Rows<'_, '_>) {
    let Rows { w: lin, a, out, panels, n, .. } = job;
    let k = lin.k;
    for (row, o) in a.chunks_exact(k).zip(out.iter_mut()) {
        for p in panels.clone() {
            let mut acc = [0.0f32; NR];
            for (kk, &x) in row.iter().enumerate() {
                for (c, acc_c) in acc.iter_mut().enumerate() {
                    *acc_c = x.mul_add(lin.value(p, kk, c), *acc_c);
                }
            }
            let c0 = (p - panels.start) * NR;
            for (c, s) in acc.iter().enumerate().take(NR.min(n - p * NR)) {
                let v = lin.bias.as_ref().map_or(*s, |b| s + b[p * NR + c]);
                o[c0 + c] = if lin.epilogue == Epilogue::GeluTanh { gelu_tanh_scalar(v) } else { v };
            }
        }
    }
}

/// f32s that start on a 64-byte boundary, so that no vector load of a panel or a packed tile
/// straddles two cache lines (a `Vec<f32>` is only 16-byte aligned: every AVX-512 load of W
/// was split; aligning measured 63 → 68 GFLOP/s on [200, 256] × [256, 1024], one thread).
#[derive(Debug)]
struct Aligned {
    buf: Vec<f32>,
    start: usize,
    len: usize,
}

impl Aligned {
    fn zeros(len: usize) -> Self {
        const SLACK: usize = 64 / size_of::<f32>() - 1;
        let buf = vec![0.0; len + SLACK];
        let start = buf.as_ptr().align_offset(64).min(SLACK);
        Self { buf, start, len }
    }

    /// `len` values over the same allocation where it holds them (their contents are then
    /// left as they were), else over a fresh zeroed one.
    fn resize(&mut self, len: usize) {
        if self.capacity() >= len {
            self.len = len;
        } else {
            *self = Self::zeros(len);
        }
    }

    /// Values this allocation holds from its aligned start.
    fn capacity(&self) -> usize {
        self.buf.len() - self.start
    }

    fn get(&self) -> &[f32] {
        &self.buf[self.start..self.start + self.len]
    }

    fn get_mut(&mut self) -> &mut [f32] {
        &mut self.buf[self.start..self.start + self.len]
    }
}

impl Clone for Aligned {
    // A copy of the Vec lands wherever the allocator puts it: align it again.
    fn clone(&self) -> Self {
        let mut copy = Self::zeros(self.len);
        copy.get_mut().copy_from_slice(self.get());
        copy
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
        a.chunks_exact(k)
            .flat_map(|row| {
                (0..n).map(move |j| b[j] as f64 + (0..k).map(|kk| row[kk] as f64 * w[kk * n + j] as f64).sum::<f64>())
            })
            .map(|v| v as f32)
            .collect()
    }

    /// A SIMD width chosen by the test: pulp's portable emulations run the 4-, 8- and 16-lane
    /// kernels (SSE / NEON, AVX2, AVX-512) on any machine, with fused multiply-adds.
    #[derive(Clone, Copy)]
    struct On<S>(S);

    impl<S: Simd + Send + Sync> Isa for On<S> {
        fn run<Op: WithSimd>(self, op: Op) -> Op::Output {
            self.0.vectorize(op)
        }
    }

    fn on_every_width(packed: &PackedLinear, a: &[f32], out_len: usize) -> [Vec<f32>; 5] {
        let run = |isa: &dyn Fn(&mut Vec<f32>)| {
            let mut out = vec![f32::NAN; out_len];
            isa(&mut out);
            out
        };
        [
            run(&|o| packed.forward(a, o)),
            run(&|o| packed.forward_on(On(pulp::Scalar128b), a, o)),
            run(&|o| packed.forward_on(On(pulp::Scalar256b), a, o)),
            run(&|o| packed.forward_on(On(pulp::Scalar512b), a, o)),
            run(&|o| packed.forward_on(On(pulp::Scalar::new()), a, o)),
        ]
    }

    #[test]
    fn products_match_a_double_precision_reference_at_every_simd_width() {
        // Narrow panels (7, 40 = 32 + 8, 48 = 32 + a half), k over one block of KC (2100 is three).
        for (m, k, n) in [
            (1, 1, 1),
            (3, 5, 7),
            (4, 16, 16),
            (9, 160, 69),
            (17, 33, 300),
            (13, 2100, 40),
            (25, 64, 48),
            (64, 640, 160),
        ] {
            let (a, w, b) = (data(m * k, 1), data(k * n, 2), data(n, 3));
            let packed = PackedLinear::new(&w, k, n, Some(&b)).expect("fits");
            let want = naive(&a, &w, &b, k, n);
            let outs = on_every_width(&packed, &a, m * n);
            for (width, out) in ["widest", "4 lanes", "8 lanes", "16 lanes", "scalar"].iter().zip(&outs) {
                let err = crate::testing::max_abs_diff(out, &want);
                assert!(err <= 1e-5 * (k as f32).sqrt(), "{width}, [{m}, {k}] × [{k}, {n}]: max error {err}");
            }
            // Every element is one chain of fused multiply-adds in k order whatever the width.
            for (width, out) in ["4 lanes", "8 lanes", "16 lanes", "scalar"].iter().zip(&outs[1..]) {
                assert_eq!(out, &outs[0], "{width} against the widest, [{m}, {k}] × [{k}, {n}]");
            }
        }
    }

    #[test]
    fn a_row_gets_the_same_bits_whatever_rows_surround_it() {
        // k over one block of KC, so partial sums are stored and resumed; 300 columns pack A's
        // tiles, 40 read them from A in place.
        let k = KC + 88;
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
        // Threads: k of one block is enough here.
        let (k, n) = (300, 300);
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
        // Many rows and over twice as many columns: threads split panels and rows.
        let tall = data(120 * k, 13);
        let (mut threaded, mut serial) = (vec![0.0; 120 * n], vec![0.0; 120 * n]);
        wide.forward(&tall, &mut threaded);
        pool.install(|| wide.forward(&tall, &mut serial));
        assert_eq!(threaded, serial);
        let mut rows = vec![0.0; 7 * n];
        wide.forward(&tall[50 * k..57 * k], &mut rows);
        assert_eq!(rows, threaded[50 * n..57 * n]);
    }

    #[test]
    fn a_column_range_gets_the_columns_of_the_whole_product_bit_for_bit() {
        // Ranges narrow (A in place) and wide (A packed), ending inside a panel, with a bias.
        let (m, k, n) = (13, 40, 230);
        let (a, w, b) = (data(m * k, 13), data(k * n, 14), data(n, 15));
        let packed = PackedLinear::new(&w, k, n, Some(&b)).expect("fits");
        let whole = &on_every_width(&packed, &a, m * n)[0];
        for cols in [0..1, 0..230, 32..40, 64..230, 96..200, 224..230] {
            let run = |isa: &dyn Fn(&mut Vec<f32>) -> bool| {
                let mut out = vec![f32::NAN; m * cols.len()];
                assert!(isa(&mut out), "{cols:?} refused");
                out
            };
            let want: Vec<f32> = whole.chunks_exact(n).flat_map(|row| row[cols.clone()].to_vec()).collect();
            let outs = [
                run(&|o| packed.forward_columns(&a, cols.clone(), o)),
                run(&|o| packed.forward_columns_on(On(pulp::Scalar128b), &a, cols.clone(), o)),
                run(&|o| packed.forward_columns_on(On(pulp::Scalar512b), &a, cols.clone(), o)),
                run(&|o| packed.forward_columns_on(On(pulp::Scalar::new()), &a, cols.clone(), o)),
            ];
            for out in &outs {
                assert_eq!(out, &want, "columns {cols:?}");
            }
        }
        // Off a panel boundary, past n or empty: refused, nothing written.
        for cols in [1..40, 200..231, 32..32] {
            let mut out = vec![7.0; m * 40];
            assert!(!packed.forward_columns(&a, cols.clone(), &mut out), "{cols:?}");
            assert!(out.iter().all(|&v| v == 7.0));
        }
    }

    #[test]
    fn the_gelu_epilogue_is_the_gelu_of_each_output_once() {
        // k over one block of KC (applied once, after the last block), A packed (300 columns)
        // and in place (40), threads (600 rows).
        for (m, k, n) in [(13, KC + 88, 300), (13, 160, 40), (600, 300, 300), (3, 5, 7)] {
            let (a, w, b) = (data(m * k, 16), data(k * n, 17), data(n, 18));
            let plain = PackedLinear::new(&w, k, n, Some(&b)).expect("fits");
            let fused = plain.clone().with_epilogue(Epilogue::GeluTanh);
            let want: Vec<f32> = on_every_width(&plain, &a, m * n)[0].iter().map(|&v| gelu_tanh_scalar(v)).collect();
            for (width, out) in
                ["widest", "4 lanes", "8 lanes", "16 lanes", "scalar"].iter().zip(on_every_width(&fused, &a, m * n))
            {
                assert_eq!(out, want, "{width}, [{m}, {k}] × [{k}, {n}]");
            }
        }
    }

    #[test]
    fn rows_and_columns_pack_the_same_weight() {
        // Two full panels and a part.
        let (k, n) = (37, 75);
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
        for short in [3, 70] {
            let column = |j: usize| if j == short { &wt[..k - 1] } else { &wt[j * k..] };
            assert!(PackedLinear::from_columns(k, n, column).is_none(), "a short column {short} is refused");
        }
        // One buffer refilled with other shapes (smaller, then larger than it held, over stale
        // values) packs what a fresh one does.
        let mut reused = PackedLinear::from_columns(k, n, |j| &wt[j * k..]).expect("fits");
        for (k2, n2) in [(20, 40), (37, 75), (50, 90), (5, 7)] {
            let w2 = data(k2 * n2, (k2 * n2) as u32);
            let a2 = data(3 * k2, 9);
            let fresh = PackedLinear::from_rows(k2, n2, |kk| &w2[kk * n2..]).expect("fits");
            assert!(reused.refill_rows(k2, n2, |kk| &w2[kk * n2..]));
            let (mut want, mut got) = (vec![0.0; 3 * n2], vec![0.0; 3 * n2]);
            fresh.forward(&a2, &mut want);
            reused.forward(&a2, &mut got);
            assert_eq!(got, want, "[{k2}, {n2}] by rows");
            assert_eq!(reused.panels.get(), fresh.panels.get(), "padding cleared too");
            let wt2: Vec<f32> = (0..n2).flat_map(|j| (0..k2).map(|kk| w2[kk * n2 + j]).collect::<Vec<_>>()).collect();
            assert!(reused.refill_columns(k2, n2, |j| &wt2[j * k2..]));
            reused.forward(&a2, &mut got);
            assert_eq!(got, want, "[{k2}, {n2}] by columns");
        }
        assert!(
            !reused.refill_rows(0, 4, |_| &w[..]) && !reused.refill_columns(4, 3, |_| &w[..2]),
            "empty or short input refused"
        );
    }

    #[test]
    fn a_product_inside_another_gets_its_own_packing_buffer() {
        let (outer_ptr, inner_ptr) = with_pack_buffer(100, |outer| {
            outer.fill(1.0);
            // As when rayon runs another product's task on a thread that is waiting.
            let inner_ptr = with_pack_buffer(300, |inner| {
                assert_eq!(inner.len(), 300);
                inner.fill(2.0);
                inner.as_ptr()
            });
            assert!(outer.iter().all(|&v| v == 1.0), "the inner product wrote into the outer one's buffer");
            (outer.as_ptr(), inner_ptr)
        });
        assert_ne!(outer_ptr, inner_ptr);
        // The thread's buffer is kept, grown when asked for more, and starts on a cache line.
        let again = with_pack_buffer(50, |b| b.as_ptr());
        assert_eq!(again, outer_ptr);
        let grown = with_pack_buffer(5000, |b| {
            assert_eq!(b.len(), 5000);
            b.as_ptr()
        });
        assert_eq!(grown as usize % 64, 0);
        assert!(with_pack_buffer(0, |b| b.is_empty()));
    }

    #[test]
    fn columns_pushed_in_chunks_and_dropped_by_panels_pack_as_at_once() {
        // Keys as a line streams in: chunks of 10, 7, 40 and 30 columns, panels dropped from the
        // front between them; each state packs as `from_columns` of the columns held.
        let (k, stride) = (40, 160);
        let keys = data(200 * stride, 21);
        let column = |j: usize| &keys[j * stride + 40..];
        let mut pushed = PackedLinear::empty();
        let (mut first, mut next) = (0, 0);
        for (chunk, drop) in [(10, 0), (7, 0), (40, 1), (30, 0), (50, 2), (1, 0)] {
            assert!(pushed.push_columns(k, chunk, |j| column(next + j)));
            next += chunk;
            pushed.drop_panels(drop);
            first = (first + drop * NR).min(next);
            let whole = PackedLinear::from_columns(k, next - first, |j| column(first + j)).expect("fits");
            assert_eq!((pushed.k(), pushed.n()), (whole.k(), whole.n()));
            assert_eq!(pushed.panels.get(), whole.panels.get(), "held {first}..{next}");
        }
        // Dropping more panels than are held empties it; a column of another k is refused.
        pushed.drop_panels(100);
        assert_eq!(pushed.n(), 0);
        let mut other = PackedLinear::empty();
        assert!(other.push_columns(k, 3, column));
        assert!(!other.push_columns(k + 1, 3, column), "a different k");
        assert!(!other.push_columns(k, 1, |_| &keys[..5]), "a short column");
    }

    #[test]
    fn a_short_last_tile_evens_out_with_the_one_before() {
        let t = |m, mr| tiles(m, mr).collect::<Vec<_>>();
        assert_eq!(t(8, 6), [(0, 4), (4, 4)]);
        assert_eq!(t(9, 6), [(0, 5), (5, 4)]);
        assert_eq!(t(10, 6), [(0, 6), (6, 4)]);
        assert_eq!(t(20, 6), [(0, 6), (6, 6), (12, 4), (16, 4)]);
        assert_eq!(t(13, 12), [(0, 7), (7, 6)]);
        assert_eq!(t(4, 3), [(0, 2), (2, 2)]);
        assert_eq!(t(5, 6), [(0, 5)]);
        assert_eq!(t(12, 6), [(0, 6), (6, 6)]);
        assert_eq!(t(0, 6), []);
        // Any m: contiguous tiles of 1..=mr rows covering 0..m.
        for mr in [3, 6, 12] {
            for m in 0..60 {
                let mut at = 0;
                for (i0, r) in tiles(m, mr) {
                    assert!(i0 == at && (1..=mr).contains(&r), "m {m} mr {mr}: {:?}", t(m, mr));
                    at += r;
                }
                assert_eq!(at, m);
            }
        }
    }

    #[test]
    fn bf16_rounds_to_nearest_with_ties_to_even() {
        let at = |bits: u32| bf16_bits(f32::from_bits(bits));
        assert_eq!(at(1.0f32.to_bits()), 0x3F80);
        assert_eq!(at(0x3F80_8000), 0x3F80, "a tie rounds to the even 0x3F80");
        assert_eq!(at(0x3F81_8000), 0x3F82, "a tie rounds to the even 0x3F82");
        assert_eq!(at(0x3F80_8001), 0x3F81, "past the tie: up");
        assert_eq!(at(0x3F80_7FFF), 0x3F80, "below the tie: down");
        assert_eq!(at((-2.5f32).to_bits()), 0xC020);
        assert_eq!(at(0x7F7F_FFFF), 0x7F80, "the largest f32 rounds to infinity");
        assert!(f32::from_bits(u32::from(at(f32::NAN.to_bits())) << 16).is_nan());
    }

    /// `w`'s values rounded to bf16, as f32.
    fn rounded(w: &[f32]) -> Vec<f32> {
        w.iter().map(|&v| f32::from_bits(u32::from(bf16_bits(v)) << 16)).collect()
    }

    #[test]
    fn bf16_weights_give_the_f32_kernels_bits_on_their_rounded_values_at_every_width() {
        // Narrow last panels, k over KC, row counts that pack A and ones that read it in place.
        for (m, k, n) in
            [(1, 1, 1), (3, 5, 7), (9, 160, 69), (13, 2100, 40), (25, 64, 48), (10, 160, 4160), (64, 640, 160)]
        {
            let (a, w, b) = (data(m * k, 11), data(k * n, 12), data(n, 13));
            let f32w = PackedLinear::new(&w, k, n, Some(&b)).expect("fits");
            let want = on_every_width(&PackedLinear::new(&rounded(&w), k, n, Some(&b)).expect("fits"), &a, m * n);
            let bf = f32w.to_precision(WeightPrecision::Bf16);
            assert_eq!(bf.precision(), WeightPrecision::Bf16);
            assert_eq!(bf.panels.get().len() * 2, f32w.panels.get().len(), "half the bytes");
            let mut out = vec![f32::NAN; m * n];
            bf.forward(&a, &mut out);
            assert_eq!(out, want[0], "widest, [{m}, {k}] × [{k}, {n}]");
            // Each width on a panel laid out for it, and on one laid out for another (the
            // scalar path reads any layout).
            for (lanes, got) in [4, 8, 16].map(|l| (l, f32w.to_bf16(l))) {
                let outs = on_every_width(&got, &a, m * n);
                for (width, out) in ["widest", "4 lanes", "8 lanes", "16 lanes", "scalar"].iter().zip(&outs) {
                    assert_eq!(out, &want[0], "bf16 for {lanes} lanes run on {width}, [{m}, {k}] × [{k}, {n}]");
                }
            }
            // Back to f32: exactly the rounded values.
            let back = bf.to_precision(WeightPrecision::F32);
            assert_eq!(
                (back.precision(), back.panels.get()),
                (WeightPrecision::F32, PackedLinear::new(&rounded(&w), k, n, None).expect("fits").panels.get())
            );
        }
    }

    #[test]
    fn a_bf16_weight_takes_no_pushed_columns_and_drops_whole_panels() {
        let (k, n) = (24, 70);
        let w = data(k * n, 21);
        let mut bf = PackedLinear::new(&w, k, n, None).expect("fits").to_bf16(8);
        let col = vec![0.5f32; k];
        assert!(!bf.push_columns(k, 1, |_| &col), "bf16 panels hold no f32 columns");
        // Dropping a panel leaves the product of the rest: columns 32.. of the whole.
        let a = data(3 * k, 22);
        let mut whole = vec![0.0; 3 * n];
        bf.forward(&a, &mut whole);
        bf.drop_panels(1);
        let mut rest = vec![0.0; 3 * (n - 32)];
        bf.forward(&a, &mut rest);
        for r in 0..3 {
            assert_eq!(rest[r * (n - 32)..(r + 1) * (n - 32)], whole[r * n + 32..(r + 1) * n]);
        }
    }

    #[test]
    fn shapes_that_do_not_fit_are_refused() {
        assert!(PackedLinear::new(&[0.0; 6], 2, 4, None).is_none());
        assert!(PackedLinear::new(&[0.0; 8], 2, 4, Some(&[0.0; 3])).is_none());
        assert!(PackedLinear::new(&[], 0, 4, None).is_none());
    }
}
