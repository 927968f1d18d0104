//! The ε-network evaluated on ranges of frames: the audio condition built in pieces and
//! per-(step, block) key/value caches, so that the sampler can stream a line in chunks and get
//! exactly the clip it would get in one go.

use std::collections::HashMap;
use std::ops::Range;
use std::sync::Arc;

use burn::tensor::{Device, Tensor};

use super::cpu::{CpuKv, CpuScratch};
use super::cpu_downsample::is_constant;
use super::{CpuNet, KvCache, PersonaGestorNet};
use crate::error::{ModelError, Result};
use crate::sampler::ChunkDenoiser;

/// z_l is computed at least this many frames at a time, so that a staircase does not run the
/// kernel-201 down-sampler on one frame at a time. On burn's path the pieces are aligned, so
/// every frame comes out of the same product shape however the line is streamed; the CPU
/// down-sampler gives each frame its own product row, so it computes the frames asked for, at
/// least this many (the first chunk's ~21 rather than 32).
const CONDITION_PIECE: usize = 16;

/// Rows below which a product changes its rounding (a one-row matrix product takes another
/// kernel): ranges shorter than this are padded.
const MIN_ROWS: usize = 2;

/// The audio condition of one line, computed in pieces: the fused tokens (z_a plus the style
/// token, which pools the whole line) up front, z_l frame ranges on demand.
#[derive(Debug, Clone)]
pub struct AudioCondition {
    fused: Tensor<3>,
    /// z_s alone in the shape of `fused`: the line's persona without its audio.
    style: Tensor<3>,
    frames: usize,
    z_l: Option<Tensor<3>>,
    /// The down-sampler's weight unfolded for its product form (shared by a model's lines).
    weight: Tensor<2>,
}

impl AudioCondition {
    /// Frames of the line.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Frames of z_l computed so far.
    pub fn ready(&self) -> usize {
        self.z_l.as_ref().map_or(0, |z| z.dims()[1])
    }

    /// The same line without its audio: z_l = DS(z_s), the style token alone (what
    /// `train --drop-audio` shows the network), for guidance that keeps the persona.
    pub fn without_audio(&self) -> AudioCondition {
        AudioCondition {
            fused: self.style.clone(),
            style: self.style.clone(),
            frames: self.frames,
            z_l: None,
            weight: self.weight.clone(),
        }
    }
}

impl PersonaGestorNet {
    /// The condition of one line from its tokens [1, T', D_tok]; nothing of z_l is computed
    /// yet (see [`extend_condition`](Self::extend_condition)).
    pub fn audio_condition(&self, tokens: Tensor<3>, frames: usize) -> Result<AudioCondition> {
        self.audio_condition_with(tokens, frames, self.downsample_weight())
    }

    /// [`audio_condition`](Self::audio_condition) with the down-sampler weight from
    /// [`downsample_weight`](Self::downsample_weight), made once for many lines.
    pub fn audio_condition_with(&self, tokens: Tensor<3>, frames: usize, weight: Tensor<2>) -> Result<AudioCondition> {
        if frames == 0 || tokens.dims()[0] != 1 || tokens.dims()[1] == 0 {
            return Err(ModelError::InvalidInput(format!(
                "a line needs one row of tokens and at least one frame, got tokens {:?} for {frames} frames",
                tokens.dims()
            )));
        }
        let (fused, style) = self.fused_and_style(tokens);
        Ok(AudioCondition { fused, style, frames, z_l: None, weight })
    }

    /// Computes z_l up to at least frame `until` (in whole pieces, at most the line).
    pub fn extend_condition(&self, cond: &mut AudioCondition, until: usize) {
        let until = until.min(cond.frames);
        let mut ready = cond.ready();
        if ready >= until {
            return;
        }
        let mut pieces: Vec<Tensor<3>> = cond.z_l.take().into_iter().collect();
        while ready < until {
            let end = (ready + CONDITION_PIECE).min(cond.frames);
            pieces.push(self.fuzzy_frames(cond.fused.clone(), cond.frames, ready..end, &cond.weight));
            ready = end;
        }
        cond.z_l = Some(Tensor::cat(pieces, 1));
    }

    /// A streaming denoiser over a batch of lines (one condition each).
    pub fn stream(&self, conditions: Vec<AudioCondition>) -> Result<NetStream<'_>> {
        if conditions.is_empty() {
            return Err(ModelError::InvalidInput("empty batch".into()));
        }
        let lengths = conditions.iter().map(AudioCondition::frames).collect();
        Ok(NetStream {
            net: self,
            conditions,
            lengths,
            unconditional: false,
            caches: Vec::new(),
            steps: HashMap::new(),
            biases: HashMap::new(),
            cpu: None,
            cpu_caches: Vec::new(),
            cpu_scratch: CpuScratch::default(),
            z_host: Vec::new(),
            fused_host: Vec::new(),
            interior_host: Vec::new(),
            steps_host: HashMap::new(),
        })
    }
}

/// The ε-network bound to a batch of lines, computing ε̂ for ranges of frames. Attention keys
/// and values of earlier frames are cached per (step, block) and trimmed to the context, the
/// condition is extended as frames are asked for, and attention biases are reused per tile
/// geometry.
pub struct NetStream<'a> {
    net: &'a PersonaGestorNet,
    conditions: Vec<AudioCondition>,
    lengths: Vec<usize>,
    /// z_l = 0 for every frame (what `train --drop-condition` shows the network): the
    /// unconditional half of classifier-free guidance.
    unconditional: bool,
    /// [step][block].
    caches: Vec<Vec<KvCache>>,
    /// n′(t) per diffusion step, [B, 1, H].
    steps: HashMap<usize, Tensor<3>>,
    /// (block, queries, keys, offset) → [h, nq, nk].
    biases: HashMap<(usize, usize, usize, usize), Tensor<3>>,
    /// The blocks on plain buffers, when the network runs on the CPU backend.
    cpu: Option<Arc<CpuNet>>,
    /// [step][block], for `cpu`.
    cpu_caches: Vec<Vec<CpuKv>>,
    /// The CPU path's step buffers, reused from step to step.
    cpu_scratch: CpuScratch,
    /// z_l of each item computed on the CPU path (or read back) so far, [frames][H] (for
    /// `cpu`: once per piece, not per step).
    z_host: Vec<Vec<f32>>,
    /// Each item's fused tokens [T'][C], read back once for the CPU down-sampler.
    fused_host: Vec<Vec<f32>>,
    /// Per item whose tokens are all one vector (the style token alone: guidance's pass without
    /// the audio), the z_l row every frame away from the line's ends shares; made once, it
    /// saves that pass the down-sampler's product (see [`constant_frames`](super::cpu_downsample::CpuDownsampler::constant_frames)).
    interior_host: Vec<Option<Vec<f32>>>,
    /// n′(t) per diffusion step, [B][H] (for `cpu`).
    steps_host: HashMap<usize, Vec<f32>>,
}

impl std::fmt::Debug for NetStream<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NetStream").field("lengths", &self.lengths).finish_non_exhaustive()
    }
}

/// Bias tiles kept per line before the cache starts over (a streamed line reuses a handful).
const MAX_BIASES: usize = 256;

impl NetStream<'_> {
    /// Runs the blocks through `cpu` ([`CpuNet`], made once per model from the same network)
    /// instead of the backend's operations; `None` keeps the backend.
    pub fn with_cpu(mut self, cpu: Option<Arc<CpuNet>>) -> Self {
        self.cpu = cpu;
        self
    }

    /// The same stream with z_l zeroed (the lines keep their lengths): the network's ε̂ without
    /// the audio, as trained by `train --drop-condition`.
    pub fn unconditional(mut self) -> Self {
        self.unconditional = true;
        self
    }

    /// Valid frames per item.
    pub fn lengths(&self) -> &[usize] {
        &self.lengths
    }

    /// Longest item, in frames.
    pub fn frames(&self) -> usize {
        self.lengths.iter().copied().max().unwrap_or(0)
    }

    /// z_l for `frames` of every item, zero past an item's end: [B, n, H].
    fn features(&mut self, frames: Range<usize>, device: &Device) -> Tensor<3> {
        let hidden = self.net.config().hidden;
        if self.unconditional {
            return Tensor::zeros([self.conditions.len(), frames.len(), hidden], device);
        }
        let pieces = self
            .conditions
            .iter_mut()
            .map(|c| {
                let valid = frames.end.min(c.frames).saturating_sub(frames.start);
                if valid == 0 {
                    return Tensor::zeros([1, frames.len(), hidden], device);
                }
                self.net.extend_condition(c, frames.start + valid);
                let z = c
                    .z_l
                    .clone()
                    .map_or_else(|| Tensor::zeros([1, valid, hidden], device), |z| z.narrow(1, frames.start, valid));
                if valid < frames.len() { z.pad((0, 0, 0, frames.len() - valid), 0.0) } else { z }
            })
            .collect::<Vec<_>>();
        if pieces.len() == 1 {
            pieces.into_iter().next().unwrap_or_else(|| Tensor::zeros([1, frames.len(), hidden], device))
        } else {
            Tensor::cat(pieces, 0)
        }
    }

    /// z_l + n′(t) for `frames` of every item as values [B·n, H], z_l zero past an item's end
    /// (what [`features`](Self::features) plus the embedding holds, for the CPU path).
    fn host_condition(&mut self, frames: Range<usize>, embed: &[f32]) -> Option<Vec<f32>> {
        let hidden = self.net.config().hidden;
        let n = frames.len();
        let b = self.conditions.len();
        self.z_host.resize_with(b, Vec::new);
        let mut c = vec![0.0; b * n * hidden];
        self.fused_host.resize_with(b, Vec::new);
        self.interior_host.resize_with(b, || None);
        let fps = self.net.config().fps;
        let downsampler = self.cpu.as_ref().and_then(|cpu| cpu.downsampler());
        for (item, cond) in self.conditions.iter_mut().enumerate() {
            let valid = frames.end.min(cond.frames).saturating_sub(frames.start);
            if valid > 0 && !self.unconditional {
                let host = &mut self.z_host[item];
                let have = host.len() / hidden;
                let until = frames.start + valid;
                if until > have && downsampler.is_none() {
                    self.net.extend_condition(cond, until);
                }
                // z_l the condition holds (made by the backend, or ahead by the caller) is used
                // as is; the CPU down-sampler makes the rest.
                if let Some(z) = cond.z_l.as_ref().filter(|_| cond.ready() > have) {
                    host.extend(
                        z.clone()
                            .narrow(1, have, cond.ready() - have)
                            .into_data()
                            .convert::<f32>()
                            .try_into_vec::<f32>()
                            .ok()?,
                    );
                }
                let have = host.len() / hidden;
                if let Some(ds) = downsampler.filter(|_| until > have) {
                    // At least a piece, so that a streamed line's products are not one frame tall.
                    let fused = &mut self.fused_host[item];
                    if fused.is_empty() {
                        *fused = cond.fused.clone().into_data().convert::<f32>().try_into_vec::<f32>().ok()?;
                        self.interior_host[item] = is_constant(fused, cond.fused.dims()[2]).then(Vec::new);
                    }
                    let range = have..until.max(have + CONDITION_PIECE).min(cond.frames);
                    match self.interior_host[item].as_mut() {
                        Some(row) => ds.constant_frames(fused, cond.frames, fps, range, host, row)?,
                        None => ds.frames(fused, cond.frames, fps, range, host)?,
                    }
                }
                let rows = host.get(frames.start * hidden..(frames.start + valid) * hidden)?;
                c[item * n * hidden..(item * n + valid) * hidden].copy_from_slice(rows);
            }
            let e = embed.get(item * hidden..(item + 1) * hidden)?;
            for row in c[item * n * hidden..(item + 1) * n * hidden].chunks_exact_mut(hidden) {
                row.iter_mut().zip(e).for_each(|(v, &ev)| *v += ev);
            }
        }
        Some(c)
    }
}

impl ChunkDenoiser for NetStream<'_> {
    fn lookahead(&self) -> usize {
        self.net.lookahead()
    }

    fn lookback(&self) -> usize {
        self.net.lookahead()
    }

    fn eps_frames(
        &mut self,
        step: usize,
        t: usize,
        x: &Tensor<3>,
        window: Range<usize>,
        frames: Range<usize>,
    ) -> Result<Tensor<3>> {
        let cfg = self.net.config();
        let [b, w, d] = x.dims();
        if d != cfg.motion_channels
            || b != self.lengths.len()
            || w != window.len()
            || frames.start < window.start
            || frames.end > window.end
        {
            return Err(ModelError::InvalidInput(format!(
                "x {:?} for window {window:?} and frames {frames:?} does not fit {} items with {} channels",
                x.dims(),
                self.lengths.len(),
                cfg.motion_channels
            )));
        }
        if t >= cfg.diffusion_steps {
            return Err(ModelError::InvalidInput(format!("step {t} ≥ N = {}", cfg.diffusion_steps)));
        }
        let device = x.device();
        let embed = self
            .steps
            .entry(t)
            .or_insert_with(|| self.net.step_embedding(&vec![t; b], &device).unsqueeze_dim::<3>(1))
            .clone();
        let n = frames.len();
        let rows = n.max(MIN_ROWS);
        if let Some(cpu) = self.cpu.clone() {
            let misfit = || {
                ModelError::InvalidInput(format!(
                    "the CPU network does not fit this stream's shapes ({} frames)",
                    frames.len()
                ))
            };
            let e = match self.steps_host.get(&t) {
                Some(e) => e.clone(),
                None => {
                    let e = embed.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|_| misfit())?;
                    self.steps_host.insert(t, e.clone());
                    e
                }
            };
            let c = self.host_condition(frames.clone(), &e).ok_or_else(misfit)?;
            if self.cpu_caches.len() <= step {
                self.cpu_caches.resize_with(step + 1, Vec::new);
            }
            return cpu
                .forward(
                    x,
                    &self.lengths,
                    window,
                    frames.clone(),
                    &c,
                    &mut self.cpu_caches[step],
                    &mut self.cpu_scratch,
                )
                .ok_or_else(misfit);
        }
        let c = self.features(frames.clone(), &device) + embed;
        let c = if rows > n { c.pad((0, 0, 0, rows - n), 0.0) } else { c };
        let mut h = self.net.encode(x.clone(), &self.lengths, window, frames.clone(), rows);
        let (blocks, last) = self.net.layers();
        if self.caches.len() <= step {
            self.caches.resize_with(step + 1, Vec::new);
        }
        let caches = &mut self.caches[step];
        caches.resize_with(blocks.len(), KvCache::default);
        let ctx = cfg.context_frames;
        if self.biases.len() > MAX_BIASES {
            self.biases.clear();
        }
        for (j, (blk, cache)) in blocks.iter().zip(caches.iter_mut()).enumerate() {
            let biases = &mut self.biases;
            let mut bias = |nq: usize, nk: usize, off: usize| {
                biases.entry((j, nq, nk, off)).or_insert_with(|| blk.tisa().band_bias(nq, nk, off, ctx)).clone()
            };
            h = blk.forward(h, c.clone(), frames.clone(), ctx, cache, &mut bias);
        }
        let eps = last.forward(h, c);
        Ok(if rows > n { eps.narrow(1, 0, n) } else { eps })
    }
}
