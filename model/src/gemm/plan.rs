//! How a product is cut: k blocks, row blocks and micro-tiles, panel groups and threads, and
//! the SIMD width it runs on.

use std::ops::Range;

use pulp::{Arch, WithSimd};
use rayon::prelude::*;

use super::kernel::{MR, Rows, TileRows, run_rows};
use super::pack::{pack_tiles, with_pack_buffer};
use super::{NR, PackedLinear};

/// Most terms of k per block (k is cut into equal blocks of at most this). A panel's block
/// outgrows L1, yet measured on one thread (best of 12 s interleaved, AVX-512), the paper's
/// [400, 1280] × [1280, 5120] and [400, 5120] × [5120, 1280] ran at 39 / 49 GFLOP/s with
/// blocks of 128, 51 / 55 with 256, 60 / 64 with 512 and 66 / 69 with 1024: fewer blocks
/// store and reload fewer partial sums, and the prefetcher keeps a panel's stream ahead.
pub(super) const KC: usize = 1024;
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

impl PackedLinear {
    pub(super) fn forward_columns_on(&self, isa: impl Isa, a: &[f32], cols: Range<usize>, out: &mut [f32]) -> bool {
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
    pub(super) fn forward_on(&self, isa: impl Isa, a: &[f32], out: &mut [f32]) {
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
pub(super) trait Isa: Copy + Send + Sync {
    fn run<Op: WithSimd>(self, op: Op) -> Op::Output;
}

/// The widest SIMD this CPU has, detected at run time.
#[derive(Clone, Copy)]
pub(super) struct Widest;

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
pub(super) fn tiles(m: usize, mr: usize) -> impl Iterator<Item = (usize, usize)> {
    let mr = mr.max(1);
    let rem = m % mr;
    let even = m > mr && rem > 0 && rem <= mr / 2;
    let full = if even { m / mr - 1 } else { m / mr };
    let tail = if even { [(mr + rem).div_ceil(2), (mr + rem) / 2] } else { [rem, 0] };
    let tail_rows =
        (0..2).filter(move |&i| tail[i] > 0).map(move |i| (full * mr + if i == 1 { tail[0] } else { 0 }, tail[i]));
    (0..full).map(move |i| (i * mr, mr)).chain(tail_rows)
}
