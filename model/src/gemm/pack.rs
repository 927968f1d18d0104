//! Packing: a weight into panels (f32 or bf16), A's rows into micro-tiles, and the aligned
//! buffers both live in.

use std::cell::RefCell;

use pulp::{Simd, WithSimd};

use super::plan::tiles;
use super::{Epilogue, NR, PackedLinear};

impl PackedLinear {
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

    /// The weight's values rounded to bf16, laid out for SIMD vectors of `lanes` f32 (4, 8 or
    /// 16; a copy as it is otherwise): at each kk of a panel, the 4-byte word `q·lanes + l` holds
    /// column `2q·lanes + l` in its low half and `(2q + 1)·lanes + l` in its high half, so one
    /// vector load gives f32 vectors 2q and 2q + 1 by a shift and a mask. The bias stays f32.
    pub(super) fn to_bf16(&self, lanes: usize) -> Self {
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
    pub(super) fn widened(&self) -> Self {
        let mut out = Aligned::zeros(self.n.div_ceil(NR) * self.k * NR);
        for (i, v) in out.get_mut().iter_mut().enumerate() {
            let (p, kk, c) = (i / (self.k * NR), i / NR % self.k, i % NR);
            *v = self.value(p, kk, c);
        }
        Self { k: self.k, n: self.n, panels: out, bf16_lanes: 0, bias: self.bias.clone(), epilogue: self.epilogue }
    }

    /// W[kk][32p + c] as the kernel reads it.
    pub(super) fn value(&self, p: usize, kk: usize, c: usize) -> f32 {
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
}

/// A's rows into `packed` in micro-tiles ([`tiles`] of `mr` rows within each block of `block`
/// rows, as [`rows`](super::kernel::rows) walks them), each tile [kk][row] over all of k, so a
/// k block of a tile is one contiguous run; nothing when `mr` is 0 (not packed, or no SIMD).
pub(super) fn pack_tiles(a: &[f32], k: usize, mr: usize, block: usize, packed: &mut [f32]) {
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
pub(super) fn with_pack_buffer<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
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
pub(super) fn bf16_bits(v: f32) -> u16 {
    let b = v.to_bits();
    if v.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

/// f32 lanes of this CPU's SIMD vectors where they divide a panel (4, 8 or 16), else 0.
pub(super) struct Lanes;

impl WithSimd for Lanes {
    type Output = usize;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> usize {
        if matches!(S::F32_LANES, 4 | 8 | 16) { S::F32_LANES } else { 0 }
    }
}

/// f32s that start on a 64-byte boundary, so that no vector load of a panel or a packed tile
/// straddles two cache lines (a `Vec<f32>` is only 16-byte aligned: every AVX-512 load of W
/// was split; aligning measured 63 → 68 GFLOP/s on [200, 256] × [256, 1024], one thread).
#[derive(Debug)]
pub(super) struct Aligned {
    buf: Vec<f32>,
    start: usize,
    len: usize,
}

impl Aligned {
    pub(super) fn zeros(len: usize) -> Self {
        const SLACK: usize = 64 / size_of::<f32>() - 1;
        let buf = vec![0.0; len + SLACK];
        let start = buf.as_ptr().align_offset(64).min(SLACK);
        Self { buf, start, len }
    }

    /// `len` values over the same allocation where it holds them (their contents are then
    /// left as they were), else over a fresh zeroed one.
    pub(super) fn resize(&mut self, len: usize) {
        if self.capacity() >= len {
            self.len = len;
        } else {
            *self = Self::zeros(len);
        }
    }

    /// Values this allocation holds from its aligned start.
    pub(super) fn capacity(&self) -> usize {
        self.buf.len() - self.start
    }

    pub(super) fn get(&self) -> &[f32] {
        &self.buf[self.start..self.start + self.len]
    }

    pub(super) fn get_mut(&mut self) -> &mut [f32] {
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
