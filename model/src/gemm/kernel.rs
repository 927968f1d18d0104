//! The SIMD micro-kernels: a micro-tile of rows through one k block of a panel, f32 or bf16,
//! and the scalar path for CPUs without SIMD lanes that divide a panel.

use std::ops::Range;

use pulp::{Simd, WithSimd};

use super::plan::{Isa, KC, tiles};
use super::{Epilogue, NR, PackedLinear};
use crate::kernels::{gelu_erf_scalar, gelu_tanh_scalar};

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
pub(super) const MR: usize = ACCUMULATORS;

/// Rows of a micro-tile when a half panel is `v` vectors across.
const fn tile_rows(v: usize) -> usize {
    ACCUMULATORS / v
}

/// Rows of a micro-tile on this CPU's SIMD width (0 without SIMD lanes that divide a panel).
pub(super) struct TileRows;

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
/// with `packed` (if any) the rows in micro-tiles ([`pack_tiles`](super::pack::pack_tiles)).
pub(super) struct Rows<'a, 'o> {
    pub(super) w: &'a PackedLinear,
    pub(super) a: &'a [f32],
    pub(super) packed: Option<&'a [f32]>,
    pub(super) out: &'a mut [&'o mut [f32]],
    pub(super) panels: Range<usize>,
    /// Columns before this one exist (W's n, or the end of [`PackedLinear::forward_columns`]'s
    /// range): the last panel's width.
    pub(super) n: usize,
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
pub(super) fn run_rows(isa: impl Isa, job: Rows<'_, '_>) {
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
                if last {
                    match lin.epilogue {
                        Epilogue::None => {}
                        Epilogue::GeluTanh => out[..r_n]
                            .iter_mut()
                            .for_each(|row| row[cols(0)].iter_mut().for_each(|v| *v = gelu_tanh_scalar(*v))),
                        Epilogue::GeluErf => out[..r_n]
                            .iter_mut()
                            .for_each(|row| row[cols(0)].iter_mut().for_each(|v| *v = gelu_erf_scalar(*v))),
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
                    acc_r[v] = madd(simd, x, wv[v], acc_r[v]);
                }
            }
        } else {
            // f32 vectors read where they are used, which leaves them to the multiply-adds'
            // memory operands and the registers to the accumulators.
            for (acc_r, &x) in acc.iter_mut().zip(&x) {
                let x = simd.splat_f32s(x);
                for v in 0..V {
                    acc_r[v] = madd(simd, x, D::vector(simd, wk, o + v), acc_r[v]);
                }
            }
        }
    });
    for (acc_r, row) in acc.iter().zip(out.iter_mut()) {
        store::<S, V>(simd, acc_r, bias, &mut row[cols.clone()]);
    }
}

/// a·b + c, fused where the machine has a fused multiply-add. WebAssembly has none: pulp's
/// fused multiply-add there, and `f32::mul_add`, call the software `fmaf` once per lane (half
/// the page's generation time in a profile), so on wasm32 it is a multiply and an add. Every
/// path of a build uses the same one, so a row keeps the same bits whatever computes it.
#[inline(always)]
fn madd<S: Simd>(simd: S, a: S::f32s, b: S::f32s, c: S::f32s) -> S::f32s {
    if cfg!(target_arch = "wasm32") { simd.add_f32s(simd.mul_f32s(a, b), c) } else { simd.mul_add_f32s(a, b, c) }
}

/// [`madd`] for one lane.
#[inline(always)]
fn madd_one(a: f32, b: f32, c: f32) -> f32 {
    if cfg!(target_arch = "wasm32") { a * b + c } else { a.mul_add(b, c) }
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

/// Without SIMD lanes that divide a panel: the same sums one lane at a time ([`madd_one`]).
fn rows_scalar(job: Rows<'_, '_>) {
    let Rows { w: lin, a, out, panels, n, .. } = job;
    let k = lin.k;
    for (row, o) in a.chunks_exact(k).zip(out.iter_mut()) {
        for p in panels.clone() {
            let mut acc = [0.0f32; NR];
            for (kk, &x) in row.iter().enumerate() {
                for (c, acc_c) in acc.iter_mut().enumerate() {
                    *acc_c = madd_one(x, lin.value(p, kk, c), *acc_c);
                }
            }
            let c0 = (p - panels.start) * NR;
            for (c, s) in acc.iter().enumerate().take(NR.min(n - p * NR)) {
                let v = lin.bias.as_ref().map_or(*s, |b| s + b[p * NR + c]);
                o[c0 + c] = match lin.epilogue {
                    Epilogue::None => v,
                    Epilogue::GeluTanh => gelu_tanh_scalar(v),
                    Epilogue::GeluErf => gelu_erf_scalar(v),
                };
            }
        }
    }
}
