//! An exponential moving average of a module's weights, for training.
//!
//! One checkpoint of a diffusion net trained on a small corpus is a noisy draw: two saves 500
//! steps apart can differ 30× in FGD. The average of the last few thousand steps' weights is
//! what such runs ship and what two recipes should be compared on.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::Tensor;

use crate::{ModelError, Result};

/// The running average `shadow ← d · shadow + (1 − d) · live` of a module's float parameters,
/// kept without autodiff. `d` warms up as min(decay, (1 + n) / (10 + n)) over the first updates
/// so that an average started from a fresh network forgets its initialisation quickly.
#[derive(Debug, Clone)]
pub struct Ema<M: Module> {
    decay: f64,
    updates: u64,
    shadow: M,
}

impl<M: Module> Ema<M> {
    /// Starts the average at `live`'s current weights (gradients dropped). `updates` is how many
    /// updates an earlier run already made (0 for a new average); it sets the warm-up.
    pub fn new(live: &M, decay: f64, updates: u64) -> Result<Self> {
        Self::resume(live.valid(), decay, updates)
    }

    /// Continues an average saved by an earlier run.
    pub fn resume(shadow: M, decay: f64, updates: u64) -> Result<Self> {
        if !(0.0..1.0).contains(&decay) {
            return Err(ModelError::InvalidInput(format!("an EMA decay must lie in [0, 1), got {decay}")));
        }
        Ok(Self { decay, updates, shadow })
    }

    /// The decay the next update uses.
    pub fn current_decay(&self) -> f64 {
        let n = self.updates as f64;
        self.decay.min((1.0 + n) / (10.0 + n))
    }

    /// Updates made so far (over all runs).
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The averaged module.
    pub fn shadow(&self) -> &M {
        &self.shadow
    }

    /// Folds `live`'s weights into the average. `live` must be the same module type with the
    /// same shapes (the network being trained); anything else is refused and the average kept.
    pub fn update(&mut self, live: &M) -> Result<()> {
        let mut collect = Collect(Vec::new());
        live.visit(&mut collect);
        let d = self.current_decay();
        let mut blend = Blend { live: collect.0.into_iter(), decay: d, problem: None };
        let next = self.shadow.clone().map(&mut blend);
        if blend.live.next().is_some() && blend.problem.is_none() {
            blend.problem = Some("the live module has more parameters than the average".into());
        }
        if let Some(p) = blend.problem {
            return Err(ModelError::InvalidInput(format!("EMA update: {p}")));
        }
        self.shadow = next;
        self.updates += 1;
        Ok(())
    }
}

/// The live parameters in visiting order, flattened and detached.
struct Collect(Vec<(Vec<usize>, Tensor<1>)>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val().without_autodiff();
        let dims = value.dims().to_vec();
        let n: usize = dims.iter().product();
        self.0.push((dims, value.reshape([n])));
    }
}

/// Blends each shadow parameter with the live one met at the same place in the traversal (the
/// two modules have one type, so their traversals agree).
struct Blend<I: Iterator<Item = (Vec<usize>, Tensor<1>)>> {
    live: I,
    decay: f64,
    problem: Option<String>,
}

impl<I: Iterator<Item = (Vec<usize>, Tensor<1>)>> ModuleMapper for Blend<I> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if self.problem.is_some() {
            return param;
        }
        let Some((dims, live)) = self.live.next() else {
            self.problem = Some("the live module has fewer parameters than the average".into());
            return param;
        };
        let decay = self.decay;
        let mut problem = None;
        let out = param.map(|shadow| {
            let shape: [usize; D] = shadow.dims();
            if dims != shape {
                problem = Some(format!("a parameter of shape {dims:?} met one of shape {shape:?}"));
                return shadow;
            }
            shadow.mul_scalar(decay) + live.reshape(shape).mul_scalar(1.0 - decay)
        });
        self.problem = problem;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::Device;

    fn weights(l: &Linear) -> Vec<f32> {
        let mut v = l.weight.val().into_data().try_to_vec::<f32>().expect("f32");
        v.extend(l.bias.as_ref().expect("bias").val().into_data().try_to_vec::<f32>().expect("f32"));
        v
    }

    /// The same layer with every weight moved by `by` (same parameter ids, as after a step).
    fn shifted(l: &Linear, by: f32) -> Linear {
        struct Add(f32);
        impl ModuleMapper for Add {
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let by = self.0;
                p.map(|t| t.add_scalar(by))
            }
        }
        l.clone().map(&mut Add(by))
    }

    #[test]
    fn the_average_follows_the_warm_up_then_the_decay() {
        let device = Device::flex();
        let a = LinearConfig::new(3, 2).init(&device);
        let mut ema = Ema::new(&a, 0.99, 0).expect("ema");
        // Update 0 uses d = 1/10: shadow = 0.1 a + 0.9 (a + 1) = a + 0.9.
        assert!((ema.current_decay() - 0.1).abs() < 1e-12);
        ema.update(&shifted(&a, 1.0)).expect("update");
        for (s, w) in weights(ema.shadow()).iter().zip(weights(&a)) {
            assert!((s - (w + 0.9)).abs() < 1e-5, "{s} vs {w} + 0.9");
        }
        // Update 1 uses d = 2/11: the shadow moves 9/11 of the way to a + 2.
        assert!((ema.current_decay() - 2.0 / 11.0).abs() < 1e-12);
        ema.update(&shifted(&a, 2.0)).expect("update");
        let expect = 0.9 * 2.0 / 11.0 + 2.0 * 9.0 / 11.0;
        for (s, w) in weights(ema.shadow()).iter().zip(weights(&a)) {
            assert!((s - (w + expect)).abs() < 1e-5, "{s} vs {w} + {expect}");
        }
        assert_eq!(ema.updates(), 2);
        // Long after the warm-up the configured decay holds.
        let late = Ema::new(&a, 0.99, 10_000).expect("ema");
        assert!((late.current_decay() - 0.99).abs() < 1e-12);
    }

    #[test]
    fn bad_decays_and_mismatched_modules_are_refused() {
        let device = Device::flex();
        let a = LinearConfig::new(3, 2).init(&device);
        for bad in [1.0, -0.1, f64::NAN, f64::INFINITY] {
            assert!(Ema::new(&a, bad, 0).is_err(), "decay {bad} refused");
        }
        let mut ema = Ema::new(&a, 0.9, 0).expect("ema");
        let before = weights(ema.shadow());
        let wider = LinearConfig::new(4, 2).init(&device);
        let err = ema.update(&wider).expect_err("shape mismatch refused");
        assert!(err.to_string().contains("shape"), "{err}");
        let no_bias = LinearConfig::new(3, 2).with_bias(false).init(&device);
        let err = ema.update(&no_bias).expect_err("fewer parameters refused");
        assert!(err.to_string().contains("fewer"), "{err}");
        assert_eq!(weights(ema.shadow()), before, "a refused update keeps the average");
        assert_eq!(ema.updates(), 0);
    }
}
