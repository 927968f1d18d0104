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

mod kernel;
mod layers;
mod pack;
mod plan;
#[cfg(test)]
mod tests;

use std::ops::Range;

pub(crate) use layers::host_values;
use pack::{Aligned, Lanes};
use plan::{Isa, Widest};

/// Output columns per packed panel (two AVX-512 vectors, four AVX2 ones).
const NR: usize = 32;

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
    /// [`gelu_tanh_scalar`](crate::kernels::gelu_tanh_scalar) of each: the MLP's first layer.
    GeluTanh,
    /// [`gelu_erf_scalar`](crate::kernels::gelu_erf_scalar) of each: WavLM's exact GELU.
    GeluErf,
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
}
