use pulp::{Simd, WithSimd};

use super::pack::{bf16_bits, with_pack_buffer};
use super::plan::{Isa, KC, tiles};
use super::*;
use crate::kernels::{gelu_erf_scalar, gelu_tanh_scalar};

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
    for (m, k, n) in
        [(1, 1, 1), (3, 5, 7), (4, 16, 16), (9, 160, 69), (17, 33, 300), (13, 2100, 40), (25, 64, 48), (64, 640, 160)]
    {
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
        for (epilogue, gelu) in
            [(Epilogue::GeluTanh, gelu_tanh_scalar as fn(f32) -> f32), (Epilogue::GeluErf, gelu_erf_scalar)]
        {
            let fused = plain.clone().with_epilogue(epilogue);
            let want: Vec<f32> = on_every_width(&plain, &a, m * n)[0].iter().map(|&v| gelu(v)).collect();
            for (width, out) in
                ["widest", "4 lanes", "8 lanes", "16 lanes", "scalar"].iter().zip(on_every_width(&fused, &a, m * n))
            {
                assert_eq!(out, want, "{epilogue:?}, {width}, [{m}, {k}] × [{k}, {n}]");
            }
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
    for (m, k, n) in [(1, 1, 1), (3, 5, 7), (9, 160, 69), (13, 2100, 40), (25, 64, 48), (10, 160, 4160), (64, 640, 160)]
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
