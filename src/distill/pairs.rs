//! Pair distillation: the teacher's samples of many windows, and a v-student trained on them.

use std::io::{Read, Write};
use std::path::Path;
use std::time::Instant;

use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use persona_gestor_model::audio::Waveform;
use persona_gestor_model::extractor::LocalExtractor;
use persona_gestor_model::net::{PersonaGestorConfig, PersonaGestorNet};
use persona_gestor_model::noise::{SeededNoise, Xoshiro};
use persona_gestor_model::sampler::{Guidance, Prediction, SamplerKind};
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::{GestureModel, ModelError, SamplerOptions};

use super::windows::{Windows, window_audio};
use super::{DistillOptions, create_parent, io_err, lr_at, teacher_guidance};
use crate::train::{TrainState, save};

/// Step counts the student is trained for: their (trailing-grid) timesteps are drawn half the
/// time, the other half uniformly, so other counts still work.
pub const STUDENT_STEPS: [usize; 3] = [1, 2, 4];

/// Teacher samples with what made them.
struct Pairs {
    frames: usize,
    dim: usize,
    /// Per pair: take index, first frame, noise seed.
    items: Vec<(usize, usize, u64)>,
    /// x̂₀* of every pair, [pairs × frames × dim].
    x0: Vec<f32>,
}

const PAIRS_MAGIC: &[u8; 8] = b"PGPAIRS1";

impl Pairs {
    fn save(&self, path: &Path) -> Result<(), ModelError> {
        let mut buf = Vec::with_capacity(32 + self.items.len() * 24 + self.x0.len() * 4);
        buf.extend_from_slice(PAIRS_MAGIC);
        for v in [self.frames, self.dim, self.items.len()] {
            buf.extend_from_slice(&(v as u64).to_le_bytes());
        }
        for &(take, start, seed) in &self.items {
            buf.extend_from_slice(&(take as u64).to_le_bytes());
            buf.extend_from_slice(&(start as u64).to_le_bytes());
            buf.extend_from_slice(&seed.to_le_bytes());
        }
        self.x0.iter().for_each(|v| buf.extend_from_slice(&v.to_le_bytes()));
        let mut f = std::fs::File::create(path).map_err(io_err(path))?;
        f.write_all(&buf).map_err(io_err(path))
    }

    fn load(path: &Path) -> Result<Self, ModelError> {
        let mut bytes = Vec::new();
        std::fs::File::open(path).and_then(|mut f| f.read_to_end(&mut bytes)).map_err(io_err(path))?;
        let bad = |reason: &str| ModelError::BadFile { path: path.to_owned(), reason: reason.to_owned() };
        if bytes.len() < 32 || &bytes[..8] != PAIRS_MAGIC {
            return Err(bad("not a pairs file"));
        }
        let word = |i: usize| bytes.get(i..i + 8).map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])));
        let (Some(frames), Some(dim), Some(n)) = (word(8), word(16), word(24)) else {
            return Err(bad("truncated header"));
        };
        let (frames, dim, n) = (frames as usize, dim as usize, n as usize);
        let need = n
            .checked_mul(24)
            .and_then(|h| n.checked_mul(frames)?.checked_mul(dim)?.checked_mul(4)?.checked_add(h))
            .and_then(|b| b.checked_add(32));
        if need != Some(bytes.len()) {
            return Err(bad("size does not match its header"));
        }
        let items = (0..n).map(|i| {
            let o = 32 + i * 24;
            (word(o).unwrap_or(0) as usize, word(o + 8).unwrap_or(0) as usize, word(o + 16).unwrap_or(0))
        });
        let items: Vec<_> = items.collect();
        let x0 = bytes[32 + n * 24..].chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        Ok(Self { frames, dim, items, x0 })
    }
}

/// Step 1: the teacher's samples of `opts.pairs` random windows (in batches of 8).
fn make_pairs(opts: &DistillOptions, teacher: &GestureModel, data: &Windows) -> Result<Pairs, ModelError> {
    let dim = teacher.net().config().motion_channels;
    let Windows { takes, long, frames, spf, .. } = data;
    let (frames, spf) = (*frames, *spf);
    if long.is_empty() {
        return Err(ModelError::InvalidInput(format!("no take is {frames} frames long with its audio")));
    }
    let mut rng = Xoshiro::new(opts.seed ^ 0xD157_111E);
    let guidance = teacher_guidance(opts.guidance, teacher.net().config())?;
    // Named even when unguided, so a weight of 1 overrides the checkpoint's own.
    let options = SamplerOptions {
        guidance: Some(guidance.unwrap_or(Guidance::new(1.0))),
        ..SamplerOptions::new(SamplerKind::Ddim {
            steps: opts.teacher_steps,
            eta: 0.0,
            grid: opts.grid(teacher.net().config()),
        })
    };
    let mut pairs =
        Pairs { frames, dim, items: Vec::with_capacity(opts.pairs), x0: Vec::with_capacity(opts.pairs * frames * dim) };
    let bar = indicatif::ProgressBar::new(opts.pairs as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} teacher samples {per_sec} ETA {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    while pairs.items.len() < opts.pairs {
        let n = (opts.pairs - pairs.items.len()).min(8);
        let picks: Vec<(usize, usize, u64)> = (0..n)
            .map(|_| {
                let take = long[rng.below(long.len())];
                (take, rng.below(takes[take].frames - frames + 1), rng.next_u64())
            })
            .collect();
        let waves = picks
            .iter()
            .map(|&(take, start, _)| window_audio(&takes[take], start, frames, spf))
            .collect::<Result<Vec<_>, _>>()?;
        let items: Vec<(&Waveform, u64)> = waves.iter().zip(&picks).map(|(w, p)| (w, p.2)).collect();
        let out = teacher.generate_batch(&items, options, &mut |_| std::ops::ControlFlow::Continue(()))?;
        for (o, p) in out.iter().zip(&picks) {
            if o.frames != frames || o.data.len() != frames * dim {
                return Err(ModelError::InvalidInput(format!(
                    "teacher gave {} frames for a window of {frames}",
                    o.frames
                )));
            }
            o.check_finite()?;
            pairs.x0.extend_from_slice(&o.data);
            pairs.items.push(*p);
        }
        bar.set_position(pairs.items.len() as u64);
    }
    bar.finish();
    Ok(pairs)
}

/// The student's diffusion step for one draw: a timestep of a [`STUDENT_STEPS`] grid half the
/// time, else uniform over the schedule.
fn draw_student_step(rng: &mut Xoshiro, grid: TimestepGrid, n: usize) -> usize {
    if rng.uniform() < 0.5 {
        let grid = grid.timesteps(n, STUDENT_STEPS[rng.below(STUDENT_STEPS.len())]);
        grid[rng.below(grid.len())]
    } else {
        rng.below(n)
    }
}

/// Runs (or resumes) distillation. Returns the final state.
pub fn distill(opts: &DistillOptions, device: &Device) -> Result<TrainState, ModelError> {
    let teacher = GestureModel::load(&opts.teacher, None, device.clone())?;
    let tcfg = teacher.net().config().clone();
    if tcfg.prediction != Prediction::Eps {
        return Err(ModelError::InvalidInput(format!("{} is already a student", opts.teacher.display())));
    }
    let data = Windows::load(opts, &tcfg)?;
    let Windows { takes, frames, spf, .. } = &data;
    let (frames, spf) = (*frames, *spf);
    let pairs_path = opts.out.with_extension("pairs");
    let pairs = match Pairs::load(&pairs_path) {
        Ok(p)
            if p.frames == frames
                && p.dim == tcfg.motion_channels
                && p.items.len() >= opts.pairs
                && p.items.iter().all(|i| i.0 < takes.len()) =>
        {
            p
        }
        _ => {
            let started = Instant::now();
            let p = make_pairs(opts, &teacher, &data)?;
            log::info!(
                "{} teacher samples (DDIM-{}) in {:.0} s",
                p.items.len(),
                opts.teacher_steps,
                started.elapsed().as_secs_f64()
            );
            create_parent(&opts.out)?;
            p.save(&pairs_path)?;
            p
        }
    };
    drop(teacher);

    let ad = device.clone().autodiff();
    ad.seed(opts.seed);
    let state_path = opts.out.with_extension("state.json");
    let optim_path = opts.out.with_extension("optim");
    let (mut net, mut state) = if opts.resume {
        let text = std::fs::read_to_string(&state_path).map_err(io_err(&state_path))?;
        let state: TrainState = serde_json::from_str(&text)
            .map_err(|e| ModelError::BadFile { path: state_path.clone(), reason: e.to_string() })?;
        (PersonaGestorNet::load(&opts.out, &ad)?, state)
    } else {
        // The teacher's weights under a v-predicting config without condition dropout (the
        // targets are the teacher's conditioned samples).
        let cfg = PersonaGestorConfig {
            prediction: Prediction::V,
            cond_dropout: 0.0,
            guidance: None,
            few_step_grid: opts.grid(&tcfg),
            ..tcfg.clone()
        };
        let json = serde_json::to_string(&cfg).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
        let bytes = std::fs::read(&opts.teacher).map_err(io_err(&opts.teacher))?;
        (PersonaGestorNet::from_bytes(bytes, &json, &opts.teacher.display().to_string(), &ad)?, TrainState::default())
    };
    if net.config().prediction != Prediction::V || net.config().motion_channels != tcfg.motion_channels {
        return Err(ModelError::InvalidInput(format!(
            "{} is not a student of {}",
            opts.out.display(),
            opts.teacher.display()
        )));
    }
    let extractor = LocalExtractor::from_config(&net.config().local, None, device)?;
    let schedule = net.schedule();
    let mut optim = AdamWConfig::new()
        .with_weight_decay(0.0)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(opts.clip)))
        .init();
    if opts.resume && optim_path.exists() {
        optim = optim
            .load(&optim_path)
            .map_err(|e| ModelError::BadFile { path: optim_path.clone(), reason: format!("{e:?}") })?;
    }
    let (b, d) = (opts.batch.max(1), tcfg.motion_channels);
    let mut rng = Xoshiro::new(opts.seed ^ (state.step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5747);
    let started = Instant::now();
    let bar = indicatif::ProgressBar::new(opts.steps as u64);
    bar.set_position(state.step as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let (mut acc, mut acc_n, mut run_steps) = (0.0f32, 0usize, 0usize);
    let title = "Distillation loss (weighted v MSE)";
    let per = frames * d;
    while state.step < opts.steps {
        if opts.minutes.is_some_and(|m| started.elapsed().as_secs_f64() > m * 60.0) {
            break;
        }
        let picks: Vec<usize> = (0..b).map(|_| rng.below(pairs.items.len())).collect();
        let mut x0 = Vec::with_capacity(b * per);
        let mut items = Vec::with_capacity(b);
        for &i in &picks {
            let (take, start, _) = pairs.items[i];
            x0.extend_from_slice(&pairs.x0[i * per..(i + 1) * per]);
            let tokens = extractor.tokens(&window_audio(&takes[take], start, frames, spf)?, device)?;
            items.push((Tensor::from_data(tokens.into_data(), &ad), frames));
        }
        let seeds: Vec<u64> = picks.iter().map(|&i| pairs.items[i].2).collect();
        // The very noise the teacher started from.
        let z = SeededNoise::new(&seeds, &vec![frames; b]).normal([b, frames, d], &ad);
        let x0 = Tensor::<3>::from_data(TensorData::new(x0, [b, frames, d]), &ad);
        let steps: Vec<usize> =
            (0..b).map(|_| draw_student_step(&mut rng, net.config().few_step_grid, schedule.len())).collect();
        let coefs: Vec<(f64, f64)> = steps.iter().map(|&t| schedule.q_sample_coefs(t)).collect();
        let col = |f: &dyn Fn(f64, f64) -> f64| {
            Tensor::<1>::from_data(
                TensorData::new(coefs.iter().map(|&(a, s)| f(a, s) as f32).collect::<Vec<_>>(), [b]),
                &ad,
            )
            .reshape([b, 1, 1])
        };
        let (sa, sb) = (col(&|a, _| a), col(&|_, s| s));
        let x_t = x0.clone() * sa.clone() + z.clone() * sb.clone();
        let v_target = z * sa - x0 * sb;
        let weight = col(&|a, s| (a * a).max(s * s));
        let cond = net.condition(items)?;
        let v = net.predict(x_t, &cond, &steps)?;
        let loss = ((v - v_target).powi_scalar(2) * weight).mean();
        let value = loss.clone().into_scalar::<f32>();
        if !value.is_finite() {
            return Err(ModelError::InvalidInput(format!("loss became {value} at step {}", state.step)));
        }
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        let lr = lr_at(state.step, opts);
        net = optim.step(lr, net, grads);
        state.step += 1;
        run_steps += 1;
        acc += value;
        acc_n += 1;
        if state.step % 10 == 0 {
            state.losses.push((state.step, acc / acc_n as f32));
            let rate = run_steps as f64 / started.elapsed().as_secs_f64().max(1e-9);
            bar.set_message(format!("loss {:.4}, {:.2} steps/s", acc / acc_n as f32, rate.min(1e6)));
            (acc, acc_n) = (0.0, 0);
        }
        bar.set_position(state.step as u64);
        if state.step % opts.save_every.max(1) == 0 {
            save(&net, &optim, &state, started, &opts.out, title)?;
        }
    }
    bar.finish();
    save(&net, &optim, &state, started, &opts.out, title)?;
    state.seconds += started.elapsed().as_secs_f64();
    Ok(state)
}
