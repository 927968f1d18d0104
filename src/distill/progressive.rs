//! Progressive distillation: stages that each halve the teacher's steps, with the jumps' loss
//! weights, the student's own path and guided students.

use std::path::Path;
use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param, ParamGroup};
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use persona_gestor_model::ModelError;
use persona_gestor_model::ema::Ema;
use persona_gestor_model::extractor::LocalExtractor;
use persona_gestor_model::net::Condition;
use persona_gestor_model::net::{PersonaGestorConfig, PersonaGestorNet};
use persona_gestor_model::noise::{SeededNoise, Xoshiro};
use persona_gestor_model::sampler::{Guidance, Prediction};
use persona_gestor_model::schedule::TimestepGrid;

use super::windows::{Drawn, Windows};
use super::{DistillOptions, create_parent, io_err, lr_at, read_config, teacher_guidance};
use crate::train::{TrainState, save};

/// How many of a module's float parameters take gradients, and how many it has.
fn trainable_params<M: Module>(module: &M) -> (usize, usize) {
    struct Count(usize, usize);
    impl ModuleVisitor for Count {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let n = param.shape().num_elements();
            self.1 += n;
            if param.is_require_grad() {
                self.0 += n;
            }
        }
    }
    let mut count = Count(0, 0);
    module.visit(&mut count);
    (count.0, count.1)
}

/// Writes a stage's student at `out`: the live weights, or their average when there is one
/// (the live weights then go beside it as `<stem>.live.safetensors`, for comparison).
fn save_stage(
    net: &PersonaGestorNet,
    average: Option<&Ema<PersonaGestorNet>>,
    optim: &burn::optim::ModuleOptimizer,
    state: &TrainState,
    started: Instant,
    out: &Path,
) -> Result<(), ModelError> {
    const TITLE: &str = "Progressive distillation loss (relative landing MSE)";
    let Some(average) = average else { return save(net, optim, state, started, out, TITLE) };
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    save(net, optim, state, started, &out.with_file_name(format!("{stem}.live.safetensors")), TITLE)?;
    average.shadow().save(out)
}

/// ᾱ below which a stage that turns an ε-teacher into a v-student takes the data's own landing
/// point as its target, not the teacher's: the teacher's x̂₀ there is its error ×σ/α > 10
/// (t ≥ 549 on the demo's schedule; clamped garbage near 799). On the demo, the teacher's
/// targets everywhere measured a loss of 3–5 (in units of v²) that did not fall in 400 steps;
/// the data's everywhere fell to 0.05 but sampled at 0.43 of the teacher's spread (FGD 7.8 at
/// 16 steps after 600 steps).
const CONVERT_FROM_DATA_BELOW: f64 = 0.01;

/// Mean squared landing error, plus `velocity` × the mean square of its frame-to-frame
/// differences: [B, T, D] → a scalar.
pub(super) fn landing_loss(error: Tensor<3>, velocity: f32) -> Tensor<1> {
    let frames = error.dims()[1];
    let plain = error.clone().powi_scalar(2).mean();
    if velocity == 0.0 || frames < 2 {
        return plain;
    }
    let diff = error.clone().narrow(1, 1, frames - 1) - error.narrow(1, 0, frames - 1);
    plain + diff.powi_scalar(2).mean() * velocity
}

/// A teacher's guidance in a distillation step: the batch's condition without its audio (as
/// the sampler's unconditional pass sees it) and the guidance.
pub(super) struct Guide {
    uncond: Condition,
    guidance: Guidance,
}

impl Guide {
    /// `guidance`'s unconditional condition for the batch `items` of `net`, beside `cond` (their
    /// conditional one).
    pub(super) fn new(
        net: &PersonaGestorNet,
        items: Vec<(Tensor<3>, usize)>,
        cond: &Condition,
        guidance: Guidance,
    ) -> Result<Self, ModelError> {
        let uncond = if guidance.keep_style {
            net.condition_keeping_audio(items, &vec![false; cond.lengths.len()])?
        } else {
            Condition { features: cond.features.zeros_like(), lengths: cond.lengths.clone() }
        };
        Ok(Self { uncond, guidance })
    }
}

/// One deterministic DDIM jump of `net` from `t` to `to` (`None`: to the clean sample), with
/// the sampler's x̂₀ clamp, on whole windows: [B, T, D] → [B, T, D]. With `guide`, x̂₀ is the
/// guided one, u + w·(c − u) of the two passes' (x̂₀ is linear in the network's output, so
/// this is the sampler's guided step).
pub(super) fn ddim_jump(
    net: &PersonaGestorNet,
    x: Tensor<3>,
    cond: &Condition,
    guide: Option<&Guide>,
    t: usize,
    to: Option<usize>,
    clip: f32,
) -> Result<Tensor<3>, ModelError> {
    let schedule = net.schedule();
    let b = x.dims()[0];
    let ts = vec![t; b];
    let mut x0 = net.predict_x0(x.clone(), cond, &ts)?;
    if let Some(g) = guide.filter(|g| g.guidance.applies(t)) {
        let u = net.predict_x0(x.clone(), &g.uncond, &ts)?;
        x0 = u.clone() + (x0 - u) * (g.guidance.weight as f32);
    }
    let x0 = x0.clamp(-clip, clip);
    let (sa, sb) = schedule.q_sample_coefs(t);
    let Some(to) = to else { return Ok(x0) };
    let eps = (x - x0.clone() * (sa as f32)) * ((1.0 / sb) as f32);
    let (sa2, sb2) = schedule.q_sample_coefs(to);
    Ok(x0 * (sa2 as f32) + eps * (sb2 as f32))
}

/// Where the student's own first jumps (`before`, from the grid's first step) take the window
/// `x0` noised by `z` to that step: the input its next jump meets when it samples, rather than
/// the data noised to the same step. No gradient flows through it.
// Internal: the network, its condition and guide, the path and the window are all distinct inputs.
#[allow(clippy::too_many_arguments)]
fn own_path(
    net: &PersonaGestorNet,
    cond: &Condition,
    guide: Option<&Guide>,
    before: &[(usize, Option<usize>)],
    x0: Tensor<3>,
    z: Tensor<3>,
    clip: f32,
    ad: &Device,
) -> Result<Tensor<3>, ModelError> {
    let device = x0.device();
    let Some(&(first, _)) = before.first() else { return Ok(x0) };
    let (sa, sb) = net.schedule().q_sample_coefs(first);
    let mut x = Tensor::<3>::from_data((x0 * (sa as f32) + z * (sb as f32)).into_data(), ad);
    for &(t, to) in before {
        x = ddim_jump(net, x, cond, guide, t, to, clip)?.detach();
    }
    Ok(Tensor::<3>::from_data(x.into_data(), &device))
}

/// The grid a stage's student runs: `steps` trailing timesteps, each followed by the next (the
/// last by the clean sample).
pub(super) fn jumps(grid: TimestepGrid, n: usize, steps: usize) -> Vec<(usize, Option<usize>)> {
    let g = grid.timesteps(n, steps);
    (0..g.len()).map(|k| (g[k], g.get(k + 1).copied())).collect()
}

/// Whether `s` student steps make every jump two of the `before` teacher steps' on
/// `grid` over `n` timesteps (the last student step's jump to the sample too).
pub(super) fn halves(grid: TimestepGrid, n: usize, before: usize, s: usize) -> bool {
    let (g, h) = (grid.timesteps(n, s), grid.timesteps(n, before));
    s >= 1 && h.len() == 2 * g.len() && h.iter().step_by(2).eq(g.iter())
}

/// Whether a stage from `before` to `s` steps is one this runs: a halving, or a stage at the
/// same count (one teacher step per jump: a change of parametrisation, or more training).
pub(super) fn stage_fits(grid: TimestepGrid, n: usize, before: usize, s: usize) -> bool {
    (s >= 1 && s == before) || halves(grid, n, before, s)
}

/// The loss weight of a student jump `t → to`: c²/max(α'², σ'²) with c = σ'α − α'σ, the
/// factor from an error in v to the landing point's error relative to its larger part
/// (signal or noise). `to = None` is the clean sample (α' = 1, σ' = 0).
pub(super) fn landing_weight(
    schedule: &persona_gestor_model::schedule::NoiseSchedule,
    t: usize,
    to: Option<usize>,
) -> f64 {
    let (sa, sb) = schedule.q_sample_coefs(t);
    let (sa2, sb2) = to.map_or((1.0, 0.0), |s| schedule.q_sample_coefs(s));
    (sb2 * sa - sa2 * sb).powi(2) / (sa2 * sa2).max(sb2 * sb2)
}

/// The expected weight of a jump's squared output error: what the jump chances are drawn in
/// proportion to, and what [`landing_loss_scale`] turns into a factor on the landing error.
/// - **ε-students:** [`landing_weight`], the landing point's error relative to its larger part.
///   Near pure noise it is ~0 (there an ε-student's x̂₀ is its error ×1/α, and training on it
///   measured as jitter), so those jumps stay as the teacher made them.
/// - **v-students:** max(α², σ²), Salimans & Ho's truncated-SNR weight max(SNR, 1) on the x̂₀
///   error (x̂₀ = α·x − σ·v moves by σ·δv), nearly the same for every jump. The first jumps of
///   a few-step grid, 799 → 599 and 599 → 399 on the demo's, set most of what later steps
///   refine (α at 399 is 0.36), and here they are trained as much as the last.
pub(super) fn jump_weight(
    prediction: Prediction,
    schedule: &persona_gestor_model::schedule::NoiseSchedule,
    t: usize,
    to: Option<usize>,
) -> f64 {
    match prediction {
        Prediction::Eps => landing_weight(schedule, t, to),
        Prediction::V => {
            let (sa, sb) = schedule.q_sample_coefs(t);
            (sa * sa).max(sb * sb)
        }
    }
}

/// The factor on a student jump's squared landing error (its DDIM step's point against the
/// teacher's) that makes it [`jump_weight`] × the squared error of the student's output.
/// A v-student's landing error is c·(v − v*), c = σ'α − α'σ; an ε-student's is c/α·(ε − ε*).
/// Both factors are finite wherever c ≠ 0 (every jump to a lower timestep).
pub(super) fn landing_loss_scale(
    prediction: Prediction,
    schedule: &persona_gestor_model::schedule::NoiseSchedule,
    t: usize,
    to: Option<usize>,
) -> f64 {
    let (sa, sb) = schedule.q_sample_coefs(t);
    let (sa2, sb2) = to.map_or((1.0, 0.0), |s| schedule.q_sample_coefs(s));
    let c = sb2 * sa - sa2 * sb;
    let per_output = match prediction {
        Prediction::V => c,
        Prediction::Eps => c / sa,
    };
    jump_weight(prediction, schedule, t, to) / (per_output * per_output).max(f64::MIN_POSITIVE)
}

/// Sampling chances ∝ weight, with a floor of 1 % of the largest so that no jump goes untrained.
pub(super) fn jump_chances(weights: &[f64]) -> Vec<f64> {
    let top = weights.iter().copied().fold(0.0, f64::max);
    let floored: Vec<f64> = weights.iter().map(|&w| w.max(0.01 * top).max(f64::MIN_POSITIVE)).collect();
    let sum: f64 = floored.iter().sum();
    floored.iter().map(|w| w / sum).collect()
}

/// The index `u ∈ (0, 1]` falls on in the cumulative `chances`.
pub(super) fn pick(chances: &[f64], u: f64) -> usize {
    let mut acc = 0.0;
    for (i, c) in chances.iter().enumerate() {
        acc += c;
        if u <= acc {
            return i;
        }
    }
    chances.len().saturating_sub(1)
}

/// Runs progressive distillation: one stage per entry of `opts.progressive`, each from the
/// previous stage's student (the first from `opts.teacher` at `opts.teacher_steps`), each
/// stopping after `opts.steps` optimiser steps or `opts.minutes / stages` minutes. The last
/// stage's student is written to `opts.out`, earlier ones beside it as `<stem>.sN.safetensors`.
pub fn distill_progressive(opts: &DistillOptions, device: &Device) -> Result<TrainState, ModelError> {
    if opts.resume {
        return Err(ModelError::InvalidInput(
            "progressive distillation does not resume: its stages are short, rerun it".into(),
        ));
    }
    if !opts.velocity.is_finite() || opts.velocity < 0.0 {
        return Err(ModelError::InvalidInput(format!(
            "the velocity weight must be finite and non-negative, got {}",
            opts.velocity
        )));
    }
    if let Some(d) = opts.ema.filter(|d| !(0.0..1.0).contains(d)) {
        return Err(ModelError::InvalidInput(format!("the EMA decay must lie in [0, 1), got {d}")));
    }
    let tcfg = read_config(&opts.teacher)?;
    let data = Windows::load(opts, &tcfg)?;
    create_parent(&opts.out)?;
    let n = tcfg.diffusion_steps;
    let student_grid = opts.grid(&tcfg);
    let mut before = opts.teacher_steps;
    for &s in &opts.progressive {
        if !stage_fits(student_grid, n, before, s) {
            return Err(ModelError::InvalidInput(format!(
                "a stage from {before} to {s} steps neither halves the jumps nor keeps them (need S = S_before / 2 on the {student_grid:?} grid, or S = S_before)"
            )));
        }
        before = s;
    }
    let extractor = LocalExtractor::from_config(&tcfg.local, None, device)?;
    let (b, d) = (opts.batch.max(1), tcfg.motion_channels);
    let clip = persona_gestor_model::sampler::DEFAULT_CLIP as f32;
    let stem = opts.out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let mut teacher_path = opts.teacher.clone();
    let mut teacher_steps = opts.teacher_steps;
    let mut state = TrainState::default();
    let minutes = opts.minutes.map(|m| m / opts.progressive.len().max(1) as f64);
    for (stage, &steps) in opts.progressive.iter().enumerate() {
        let teacher = PersonaGestorNet::load(&teacher_path, device)?;
        let ad = device.clone().autodiff();
        ad.seed(opts.seed + stage as u64);
        let init =
            if stage == 0 { opts.init.clone().unwrap_or_else(|| opts.teacher.clone()) } else { teacher_path.clone() };
        // The student starts as its init in the init's own parametrisation: the teacher itself
        // (ε) by default, so the first stage begins at the teacher's DDIM, not from ε-weights
        // read as a v-network (which predict x̂₀ ≈ −x at high noise: FGD 26 after 300 steps).
        let init_cfg = read_config(&init)?;
        if init_cfg.motion_channels != tcfg.motion_channels {
            return Err(ModelError::InvalidInput(format!(
                "{} is not a student of {}",
                init.display(),
                opts.teacher.display()
            )));
        }
        let prediction = if stage == 0 { opts.prediction.unwrap_or(init_cfg.prediction) } else { init_cfg.prediction };
        // A stage at the teacher's count that changes ε into v learns v from the data where the
        // teacher's x̂₀ says nothing ([`CONVERT_FROM_DATA_BELOW`]), from the teacher elsewhere.
        let converting = steps == teacher_steps && prediction != teacher.config().prediction;
        if converting {
            log::info!(
                "stage {}: {:?} → {prediction:?} at {steps} steps: the data's landing as the target where ᾱ < {CONVERT_FROM_DATA_BELOW}, the teacher's elsewhere",
                stage + 1,
                teacher.config().prediction
            );
        }
        // The first stage's teacher guides as asked (or as its config says); a one-pass student
        // learns the guided jumps and carries no guidance, so later stages' teachers guide
        // only where the student keeps it (`guided_student`).
        let guidance = if stage == 0 {
            teacher_guidance(opts.guidance, teacher.config())?
        } else {
            teacher.config().guidance.filter(Guidance::is_active)
        };
        if opts.guided_student && guidance.is_none() {
            return Err(ModelError::InvalidInput(format!(
                "a guided student needs a guided teacher: {} has no guidance (give --guidance W)",
                teacher_path.display()
            )));
        }
        if let Some(g) = guidance {
            log::info!(
                "stage {}: the teacher guided at weight {} (t {:?}{}), the student {}",
                stage + 1,
                g.weight,
                g.steps,
                if g.keep_style { ", keeping style" } else { "" },
                if opts.guided_student { "too" } else { "in one pass" }
            );
        }
        let student_guidance = if opts.guided_student { guidance } else { None };
        let cfg = PersonaGestorConfig {
            cond_dropout: 0.0,
            student_steps: Some(steps),
            prediction,
            guidance: student_guidance,
            few_step_grid: student_grid,
            ..init_cfg
        };
        let json = serde_json::to_string(&cfg).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
        let bytes = std::fs::read(&init).map_err(io_err(&init))?;
        let mut net = PersonaGestorNet::from_bytes(bytes, &json, &init.display().to_string(), &ad)?;
        if !opts.train_only.is_empty() {
            net = net
                .set_require_grad(false)
                .set_require_grad_group(ParamGroup::from_any_predicates(opts.train_only.clone()), true);
            let (trained, all) = trainable_params(&net);
            if trained == 0 {
                return Err(ModelError::InvalidInput(format!(
                    "no parameter's path contains any of {:?}",
                    opts.train_only
                )));
            }
            log::info!(
                "stage {}: training {trained} of {all} parameters (paths containing {:?})",
                stage + 1,
                opts.train_only
            );
        }
        let schedule = net.schedule();
        let grid = jumps(student_grid, schedule.len(), steps);
        let teacher_grid = student_grid.timesteps(schedule.len(), teacher_steps);
        // Each jump's loss weight (the landing point's error relative to its larger part) and
        // the chance of training on it: near-pure-noise jumps weigh ~0 and would waste steps.
        let weights: Vec<f64> = grid.iter().map(|&(t, to)| jump_weight(prediction, &schedule, t, to)).collect();
        let chances = jump_chances(&weights);
        log::info!(
            "stage {}: jumps {grid:?}, weights {:?}",
            stage + 1,
            weights.iter().map(|w| format!("{w:.2e}")).collect::<Vec<_>>()
        );
        let mut average = opts.ema.map(|d| Ema::new(&net, d, 0)).transpose()?;
        // Per jump, the running mean of its unweighed loss (`balance_jumps`).
        let mut running: Vec<Option<f64>> = vec![None; grid.len()];
        let mut optim = AdamWConfig::new()
            .with_weight_decay(0.0)
            .with_grad_clipping(Some(GradientClippingConfig::Norm(opts.clip)))
            .init();
        let mut rng = Xoshiro::new(opts.seed ^ 0x9D15_7111 ^ ((stage as u64) << 32));
        let out = if stage + 1 == opts.progressive.len() {
            opts.out.clone()
        } else {
            opts.out.with_file_name(format!("{stem}.s{steps}.safetensors"))
        };
        let started = Instant::now();
        let mut stage_state = TrainState::default();
        let (mut acc, mut acc_n) = (0.0f32, 0usize);
        log::info!("stage {}: {teacher_steps} → {steps} steps, teacher {}", stage + 1, teacher_path.display());
        while stage_state.step < opts.steps {
            if minutes.is_some_and(|m| started.elapsed().as_secs_f64() > m * 60.0) {
                break;
            }
            let Drawn { frames, x0, items, titems } = data.draw(&mut rng, b, d, &extractor, device, &ad)?;
            // One grid jump for the whole batch: the teacher's two steps are batched together.
            let j = if opts.balance_jumps {
                ((rng.uniform() * grid.len() as f64) as usize).min(grid.len() - 1)
            } else {
                pick(&chances, rng.uniform())
            };
            let (t, to) = grid[j];
            let k = teacher_grid
                .iter()
                .position(|&g| g == t)
                .ok_or_else(|| ModelError::InvalidInput(format!("t = {t} is not on the teacher's grid")))?;
            // On a halving grid every student jump has one teacher step inside it; at the same
            // count the teacher takes the student's jump in one step.
            let mid = if steps == teacher_steps {
                None
            } else {
                Some(
                    teacher_grid
                        .get(k + 1)
                        .copied()
                        .ok_or_else(|| ModelError::InvalidInput(format!("no teacher step follows t = {t}")))?,
                )
            };
            let seeds: Vec<u64> = (0..b).map(|_| rng.next_u64()).collect();
            let z = SeededNoise::new(&seeds, &vec![frames; b]).normal([b, frames, d], device);
            let x0 = Tensor::<3>::from_data(TensorData::new(x0, [b, frames, d]), device);
            let (sa, sb) = schedule.q_sample_coefs(t);
            let cond = net.condition(items.clone())?;
            // A guided student's own unconditional pass, with gradients through both.
            let sguide = student_guidance.map(|g| Guide::new(&net, items, &cond, g)).transpose()?;
            let x_t = if opts.own_path && j > 0 {
                own_path(&net, &cond, sguide.as_ref(), &grid[..j], x0.clone(), z.clone(), clip, &ad)?
            } else {
                x0.clone() * (sa as f32) + z.clone() * (sb as f32)
            };
            let target = if converting && sa * sa < CONVERT_FROM_DATA_BELOW {
                // The data's own landing: x₀ and the noise at `to`, a DDIM step with x̂₀ = x₀.
                let (sa2, sb2) = to.map_or((1.0, 0.0), |s| schedule.q_sample_coefs(s));
                x0 * (sa2 as f32) + z * (sb2 as f32)
            } else {
                let tcond = teacher.condition(titems.clone())?;
                let guide = guidance.map(|g| Guide::new(&teacher, titems, &tcond, g)).transpose()?;
                let guide = guide.as_ref();
                // The teacher's two steps t → mid → to (`to` the sample after the last), or its one.
                match mid {
                    Some(mid) => ddim_jump(
                        &teacher,
                        ddim_jump(&teacher, x_t.clone(), &tcond, guide, t, Some(mid), clip)?,
                        &tcond,
                        guide,
                        mid,
                        to,
                        clip,
                    )?,
                    None => ddim_jump(&teacher, x_t.clone(), &tcond, guide, t, to, clip)?,
                }
            };
            // The student's own DDIM step (its x̂₀ clamped as the sampler does), compared with the
            // teacher's two where they land ([`landing_loss_scale`]).
            let x_t = Tensor::<3>::from_data(x_t.into_data(), &ad);
            let target = Tensor::<3>::from_data(target.into_data(), &ad);
            let landing = ddim_jump(&net, x_t, &cond, sguide.as_ref(), t, to, clip)?;
            // Importance-sampled: 1 / (chance · jumps) keeps the mean loss that of uniform
            // sampling.
            let raw = landing_loss(landing - target, opts.velocity);
            let scale = if opts.balance_jumps {
                let value = raw.clone().into_scalar::<f32>() as f64;
                let mean = *running[j].get_or_insert(value);
                running[j] = Some(0.9 * mean + 0.1 * value);
                1.0 / mean.max(f64::MIN_POSITIVE)
            } else {
                landing_loss_scale(net.config().prediction, &schedule, t, to) / (chances[j] * grid.len() as f64)
            };
            let loss = raw * (scale as f32);
            let value = loss.clone().into_scalar::<f32>();
            if !value.is_finite() {
                return Err(ModelError::InvalidInput(format!(
                    "loss became {value} at stage {} step {}",
                    stage + 1,
                    stage_state.step
                )));
            }
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(lr_at(stage_state.step, opts), net, grads);
            if let Some(a) = average.as_mut() {
                a.update(&net)?;
            }
            stage_state.step += 1;
            state.step += 1;
            acc += value;
            acc_n += 1;
            if stage_state.step % 10 == 0 {
                stage_state.losses.push((stage_state.step, acc / acc_n as f32));
                state.losses.push((state.step, acc / acc_n as f32));
                log::debug!("stage {} step {}: loss {:.4}", stage + 1, stage_state.step, acc / acc_n as f32);
                (acc, acc_n) = (0.0, 0);
            }
            if stage_state.step % opts.save_every.max(1) == 0 {
                save_stage(&net, average.as_ref(), &optim, &stage_state, started, &out)?;
            }
        }
        save_stage(&net, average.as_ref(), &optim, &stage_state, started, &out)?;
        state.seconds += started.elapsed().as_secs_f64();
        log::info!(
            "stage {}: {} steps in {:.1} min, last loss {:.4}",
            stage + 1,
            stage_state.step,
            started.elapsed().as_secs_f64() / 60.0,
            stage_state.losses.last().map_or(f32::NAN, |l| l.1)
        );
        teacher_path = out;
        teacher_steps = steps;
    }
    Ok(state)
}
