//! CPU kernels where the backend's generic element-wise ops cost more than the products
//! around them. burn's CPU backend evaluates `tanh` and `powf` with one scalar libm call per
//! element; in the MLP's tanh-GELU that was a quarter of a denoising step. On the CPU device
//! the GELU here runs one vectorisable pass instead; other devices (and autodiff, which needs
//! the graph) keep burn's op.

use burn::tensor::activation::gelu_approximate;
use burn::tensor::{Device, Tensor, TensorData};
use pulp::{Simd, WithSimd};

/// √(2/π).
const SQRT_2_OVER_PI: f32 = 0.797_884_6;

/// e^a for a ∈ [−88, 88]: 2^k·e^r with |r| ≤ ln2/2 and a degree-6 polynomial (Cephes' expf
/// coefficients, relative error ≈ 1e-7). Branch-free and free of float-to-int casts, so loops
/// over it vectorise.
#[inline(always)]
pub(crate) fn exp_fast(a: f32) -> f32 {
    let a = a.clamp(-87.0, 87.0);
    // Round to nearest with the 1.5·2²³ trick: plain adds, where `round` would be a libm call
    // that stops the loop from vectorising.
    const SHIFT: f32 = 12_582_912.0;
    let shifted = a * std::f32::consts::LOG2_E + SHIFT;
    let k = shifted - SHIFT;
    // The same k as an integer, read from the shifted float's low mantissa bits: `k as i32`
    // (a saturating cast) kept the loops around this scalar, 2.4× slower in the GELU pass.
    let ki = (shifted.to_bits() as i32).wrapping_sub(SHIFT.to_bits() as i32);
    // ln 2 split in two so that r keeps full precision.
    let r = a - k * 0.693_359_4 - k * -2.121_944_4e-4;
    let z = r * r;
    let p = (((((1.987_569_2e-4 * r + 1.398_2e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 0.166_666_65) * r
        + 0.5)
        * z
        + r
        + 1.0;
    p * f32::from_bits((ki.wrapping_add(127) as u32) << 23)
}

/// The tanh-approximated GELU of one value: 0.5·x·(1 + tanh(√(2/π)(x + 0.044715x³))),
/// with tanh(z) = 1 − 2/(1 + e^{2z}) (its absolute error, ≈ 1e-7, is what the GELU sees).
#[inline(always)]
pub fn gelu_tanh_scalar(x: f32) -> f32 {
    let z = (SQRT_2_OVER_PI * (x + 0.044_715 * x * x * x)).clamp(-9.0, 9.0);
    let t = 1.0 - 2.0 / (1.0 + exp_fast(2.0 * z));
    0.5 * x * (1.0 + t)
}

/// The exact (erf) GELU of one value, 0.5·x·(1 + erf(x/√2)), as WavLM and HF's `"gelu"` use
/// it. With u = |x|/√2, h = erfc(u)/2 is Abramowitz & Stegun's 7.1.26 (erf's absolute error
/// ≤ 1.5e-7, so the GELU's is ≤ 7.5e-8·|x|) and the GELU is x·(1 − h) for x ≥ 0 and x·h below:
/// no 1 − erf cancellation for negative x. Its e^{−u²} is the polynomial e^x (`exp_fast`), so
/// the loops vectorise where libm's erf is a call per element.
#[inline(always)]
pub fn gelu_erf_scalar(x: f32) -> f32 {
    let u = (x * std::f32::consts::FRAC_1_SQRT_2).abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * u);
    let poly = ((((1.061_405_4 * t - 1.453_152) * t + 1.421_413_8) * t - 0.284_496_74) * t + 0.254_829_6) * t;
    let h = 0.5 * poly * exp_fast(-u * u);
    if x >= 0.0 { x * (1.0 - h) } else { x * h }
}

/// SiLU of one value: x / (1 + e^{−x}).
#[inline(always)]
pub fn silu_scalar(x: f32) -> f32 {
    x / (1.0 + exp_fast(-x))
}

/// An element-wise pass, run by [`wide`].
pub(crate) trait Pass {
    type Output;
    /// The pass's loops; implementations are `#[inline(always)]`, so that they land inside the
    /// SIMD context.
    fn run(self) -> Self::Output;
}

/// A [`Pass`] as pulp's SIMD operation.
struct Wide<P>(P);

impl<P: Pass> WithSimd for Wide<P> {
    type Output = P::Output;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> P::Output {
        self.0.run()
    }
}

/// Runs `pass` inside pulp's dispatch, so that its loops are compiled for the widest SIMD the
/// CPU has (16 lanes on AVX-512, 8 on AVX2, not SSE2's 4). A closure handed to `dispatch`
/// was not inlined there: profiled on the AVX-512 machine, the softmax and LayerNorm passes ran
/// as 4-lane SSE code. Rust never fuses a multiply and an add on its own, so the results are
/// the plain loop's.
#[inline(always)]
pub(crate) fn wide<P: Pass>(pass: P) -> P::Output {
    pulp::Arch::new().dispatch(Wide(pass))
}

/// Lanes of [`lane_max`] and [`lane_sum`]: one AVX-512 register, two AVX2 ones.
pub(crate) const LANES: usize = 16;

/// The largest value (−∞ for none; NaN ignored, as `f32::max`), in [`LANES`] lanes: a maximum
/// is exact in any order, so it is the sequential fold's value, without its serial chain.
#[inline(always)]
pub(crate) fn lane_max(v: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let chunks = v.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (m, &x) in lanes.iter_mut().zip(c) {
            *m = m.max(x);
        }
    }
    tail.iter().chain(&lanes).fold(f32::NEG_INFINITY, |m, &x| m.max(x))
}

/// Σ f(v) in [`LANES`] lanes (element j goes to lane j mod 16, the lanes are then added in
/// order, then the tail): a fixed order for a given length, so a row's sum depends on that row
/// alone, without the serial chain of a sequential sum (one add per 4 cycles: 6 % of a
/// 200-frame step in the softmax and LayerNorm rows).
#[inline(always)]
pub(crate) fn lane_sum(v: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut lanes = [0.0f32; LANES];
    let chunks = v.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &x) in lanes.iter_mut().zip(c) {
            *a += f(x);
        }
    }
    lanes.iter().copied().chain(tail.iter().map(|&x| f(x))).fold(0.0, |a, x| a + x)
}

/// Applies `f` to every element in one pass on the CPU device; elsewhere (and under autodiff,
/// which needs the graph) `fallback` does it with burn's ops.
fn map_cpu<const D: usize>(x: Tensor<D>, f: impl Fn(f32) -> f32, fallback: fn(Tensor<D>) -> Tensor<D>) -> Tensor<D> {
    let device = x.device();
    if device.is_autodiff() || device != Device::flex() {
        return fallback(x);
    }
    let shape = x.shape();
    match x.clone().into_data().convert::<f32>().try_into_vec::<f32>() {
        Ok(mut v) => {
            // Monomorphised per kernel, so the loop inlines it and vectorises.
            v.iter_mut().for_each(|e| *e = f(*e));
            Tensor::from_data(TensorData::new(v, shape), &device)
        }
        Err(_) => fallback(x),
    }
}

/// [`gelu_approximate`] (the tanh form), in one pass on the CPU device.
pub fn gelu_tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_cpu(x, gelu_tanh_scalar, gelu_approximate)
}

/// [`silu`](burn::tensor::activation::silu), in one pass on the CPU device.
pub fn silu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_cpu(x, silu_scalar, burn::tensor::activation::silu)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// e^a, with k taken by a cast as it was before: the bit trick must give the same k.
    fn exp_by_cast(a: f32) -> f32 {
        let a = a.clamp(-87.0, 87.0);
        let k = (a * std::f32::consts::LOG2_E + 12_582_912.0) - 12_582_912.0;
        let r = a - k * 0.693_359_4 - k * -2.121_944_4e-4;
        let z = r * r;
        let p = (((((1.987_569_2e-4 * r + 1.398_2e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 0.166_666_65)
            * r
            + 0.5)
            * z
            + r
            + 1.0;
        p * f32::from_bits(((k as i32 + 127) as u32) << 23)
    }

    #[test]
    fn fast_exp_is_close_to_exp_and_its_exponent_is_the_rounded_one() {
        for a in (-200_000..=200_000).map(|i| i as f32 * 4.5e-4).chain([-1e9, -88.0, -87.0, 87.0, 88.0, 1e9, 0.0, -0.0])
        {
            let got = exp_fast(a);
            assert_eq!(got.to_bits(), exp_by_cast(a).to_bits(), "a = {a}");
            let want = f64::from(a.clamp(-87.0, 87.0)).exp();
            assert!((f64::from(got) - want).abs() <= 3e-7 * want, "a = {a}: {got} vs {want}");
        }
    }

    #[test]
    fn fast_gelu_matches_the_tanh_gelu() {
        let xs: Vec<f32> = (-2000..=2000).map(|i| i as f32 * 0.006).chain([-60.0, -9.5, 1e-7, 30.0, 88.5]).collect();
        for &x in &xs {
            let z = SQRT_2_OVER_PI * (x + 0.044_715 * x * x * x);
            let want = (0.5 * f64::from(x) * (1.0 + f64::from(z).tanh())) as f32;
            let got = gelu_tanh_scalar(x);
            assert!((got - want).abs() <= 2e-6 * want.abs().max(1.0), "x = {x}: {got} vs {want}");
        }
        let device = Device::flex();
        let t = Tensor::<2>::from_data(TensorData::new(xs[..4000].to_vec(), [40, 100]), &device);
        let a = gelu_tanh(t.clone()).into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
        let b = gelu_approximate(t.clone()).into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
        let worst = crate::testing::max_abs_diff(&a, &b);
        assert!(worst < 2e-6, "differs from burn's op by {worst}");
        let a = silu(t.clone()).into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
        let b = burn::tensor::activation::silu(t).into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
        let worst =
            crate::testing::worst(a.iter().zip(&b).zip(&xs).map(|((x, y), v)| (x - y).abs() / v.abs().max(1.0)));
        assert!(worst < 2e-6, "SiLU differs from burn's op by {worst}");
    }

    #[test]
    fn erf_gelu_matches_the_exact_gelu_and_burns() {
        // erf by its Taylor series in f64 (exact to ~1e-11 for |x| ≤ 5; beyond, the GELU is x or
        // 0 to within 1.5e-6·|x|).
        let erf = |x: f64| {
            let (mut term, mut sum) = (x, 0.0);
            for n in 0..200 {
                sum += term / f64::from(2 * n + 1);
                term *= -x * x / f64::from(n + 1);
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        };
        let xs: Vec<f32> =
            (-1500..=1500).map(|i| i as f32 * 0.004).chain([-60.0, -8.0, 1e-7, -1e-7, 30.0, 88.5]).collect();
        for &x in &xs {
            let v = f64::from(x);
            let got = f64::from(gelu_erf_scalar(x));
            let (want, tol) = if v.abs() > 5.0 {
                (v.max(0.0), 1.5e-6 * v.abs())
            } else {
                (0.5 * v * (1.0 + erf(v / std::f64::consts::SQRT_2)), 2e-7 * v.abs().max(1.0))
            };
            assert!((got - want).abs() <= tol, "x = {x}: {got} vs {want}");
        }
        let device = Device::flex();
        let t = Tensor::<2>::from_data(TensorData::new(xs[..3000].to_vec(), [30, 100]), &device);
        let b = burn::tensor::activation::gelu(t).into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
        let worst =
            crate::testing::max_abs_diff(&xs[..3000].iter().map(|&x| gelu_erf_scalar(x)).collect::<Vec<_>>(), &b);
        assert!(worst < 1e-6, "differs from burn's GELU by {worst}");
    }
}
