//! `persona-gestor bake`: a game's whole dialogue script to animation clips. Every line
//! becomes a `.glb` (skeleton + one animation), a `.bvh` and optionally a `.csv` of features,
//! listed in one `manifest.json`. A cache key per line (its audio samples, the checkpoint, the
//! motion pipeline and every setting that changes the clip) makes a rerun regenerate nothing
//! unchanged, and what it regenerates comes out bit-identical. Lines are split across machines
//! by [`shard`] and joined again by [`merge`].

pub mod manifest;
pub mod shard;

use std::collections::{BTreeMap, BTreeSet};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::tensor::Device;
use persona_gestor_model::audio::{Pcm, decode_wav_pcm};
use persona_gestor_model::sampler::{SamplerKind, SamplerOptions};
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::steering::Steer;
use persona_gestor_model::{
    ChunkPlan, GestureFeatures, GestureGenerator, ModelError, ModelOptions, OFFLINE_CHUNK, SmoothedBatch,
    open_generator_with_student, student_path,
};
use persona_gestor_motion::cue::LineScript;
use persona_gestor_motion::{MotionClip, MotionPipeline};

use manifest::{BakeInfo, BakeManifest, BakedLine, LineFiles, LineSpec, SCHEMA_VERSION, read_input};
use shard::Shard;

/// Why a bake (or a merge) could not run at all. A bad line only fails that line.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BakeError {
    /// The input folder, list or a shard manifest is unusable.
    #[error("{0}")]
    Input(String),
    /// The model could not be loaded.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// An output could not be written.
    #[error("cannot write {0}")]
    Output(String),
}

/// Settings of a bake.
#[derive(Debug, Clone)]
pub struct BakeOptions {
    /// A folder of WAVs, or a `.csv` / `.json` list of lines.
    pub input: PathBuf,
    /// The output folder.
    pub out: PathBuf,
    /// The checkpoint (with `<name>.pipeline.json` beside it).
    pub checkpoint: PathBuf,
    /// HF WavLM folder, for checkpoints that need one.
    pub wavlm: Option<PathBuf>,
    /// Sources are recorded relative to this folder (what the game loads them as); default:
    /// the input folder.
    pub asset_root: Option<PathBuf>,
    /// DDIM steps of lines that do not name theirs.
    pub steps: usize,
    /// DDIM η.
    pub eta: f64,
    /// Mixed into every line's seed.
    pub seed: u64,
    /// Also write the normalised features as CSV.
    pub csv: bool,
    /// Which part of the bake this process does.
    pub shard: Shard,
    /// Lines generated together in one batch.
    pub batch: usize,
    /// Batches generated at once, one thread each (`None`: one per core).
    pub jobs: Option<usize>,
    /// Show a progress bar.
    pub progress: bool,
    /// How the model runs (CPU kernels, step weights, the student).
    pub model: ModelOptions,
    /// Steer the arms to rest in every pause of a line (as the plugin does by default).
    pub settle_pauses: bool,
}

/// What a bake did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BakeSummary {
    /// Lines generated.
    pub done: usize,
    /// Lines whose files were up to date.
    pub cached: usize,
    /// Lines that failed, with why.
    pub failed: Vec<(String, String)>,
    /// Lines of other shards.
    pub elsewhere: usize,
    /// Wall time of the generation, seconds.
    pub seconds: f64,
    /// Seconds of motion generated.
    pub motion_seconds: f64,
    /// Where the manifest went.
    pub manifest: PathBuf,
}

fn hex(h: blake3::Hash) -> String {
    h.to_hex().to_string()
}

fn hash_file(path: &Path) -> Result<blake3::Hash, BakeError> {
    let bytes = std::fs::read(path).map_err(|e| BakeError::Input(format!("{}: {e}", path.display())))?;
    Ok(blake3::hash(&bytes))
}

/// The cache key of a line: everything that decides its clip.
pub fn cache_key(info: &BakeInfo, pcm: &Pcm, seed: u64, steps: usize, script: &LineScript, settle: bool) -> String {
    let mut h = blake3::Hasher::new();
    h.update(&SCHEMA_VERSION.to_le_bytes());
    h.update(info.checkpoint_hash.as_bytes());
    h.update(info.pipeline_hash.as_bytes());
    h.update(&info.eta.to_le_bytes());
    let (w, o) = info.smoothing.unwrap_or((0, 0));
    h.update(&(w as u64).to_le_bytes());
    h.update(&(o as u64).to_le_bytes());
    h.update(&seed.to_le_bytes());
    h.update(&(steps as u64).to_le_bytes());
    // The grid follows the step count, but which grid a count gets has changed before (the
    // rule for configs without a few-step grid; a config's own is in the checkpoint's hash).
    h.update(format!("{:?}", TimestepGrid::for_steps(steps, TimestepGrid::Truncated)).as_bytes());
    // Pause settling and the cues (sidecar and list) steer the sampler.
    h.update(&[u8::from(settle)]);
    h.update(serde_json::to_string(script).unwrap_or_default().as_bytes());
    h.update(&pcm.sample_rate.to_le_bytes());
    h.update(&(pcm.channels as u64).to_le_bytes());
    for v in &pcm.interleaved {
        h.update(&v.to_le_bytes());
    }
    hex(h.finalize())
}

/// A line as the bake sees it once its audio has been read once: its length and cache key, or
/// why it cannot be read. The samples are not kept (a script of tens of thousands of lines
/// would not fit in memory); a line's audio is read again when it is generated.
struct Prepared {
    spec: LineSpec,
    path: PathBuf,
    id: String,
    source: String,
    seed: u64,
    steps: usize,
    /// Its cues and word timings (the sidecar's, then the list's).
    script: LineScript,
    /// (seconds, cache key).
    audio: Result<(f64, String), String>,
}

impl Prepared {
    fn seconds(&self) -> f64 {
        self.audio.as_ref().map_or(0.0, |(s, _)| *s)
    }
}

fn read_pcm(path: &Path) -> Result<Pcm, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    decode_wav_pcm(std::io::Cursor::new(bytes)).map_err(|e| e.to_string())
}

fn slash(p: &Path) -> String {
    p.components().map(|c| c.as_os_str().to_string_lossy().into_owned()).collect::<Vec<_>>().join("/")
}

/// A line's seed when the input names none: the base seed mixed with the line's id.
fn derived_seed(base: u64, id: &str) -> u64 {
    let h = blake3::hash(id.as_bytes());
    let mut b = [0u8; 8];
    b.copy_from_slice(&h.as_bytes()[..8]);
    u64::from_le_bytes(b) ^ base
}

fn prepare(base: &Path, root: &Path, spec: LineSpec, opts: &BakeOptions, info: &BakeInfo) -> Prepared {
    let path = if spec.path.is_absolute() { spec.path.clone() } else { base.join(&spec.path) };
    let rel = path.strip_prefix(root).map_or_else(|_| spec.path.clone(), Path::to_path_buf);
    let source = slash(&rel);
    let id = slash(&rel.with_extension(""));
    let seed = spec.seed.unwrap_or_else(|| derived_seed(opts.seed, &id));
    let steps = spec.steps.unwrap_or(opts.steps);
    let script = crate::line_cues::line_script(&path, &spec.cues);
    let audio = match (&script, steps) {
        (Err(e), _) => Err(format!("{source}: {e}")),
        (_, 0) => Err(format!("{source}: 0 DDIM steps (a line needs at least 1)")),
        (Ok(script), _) => {
            read_pcm(&path).map(|pcm| (pcm.seconds(), cache_key(info, &pcm, seed, steps, script, opts.settle_pauses)))
        }
    };
    let script = script.unwrap_or_default();
    let steps = steps.max(1);
    Prepared { spec, path, id, source, seed, steps, script, audio }
}

/// Writes one line's files; returns its manifest entry.
fn write_line(
    out: &Path,
    line: &Prepared,
    key: &str,
    feats: &GestureFeatures,
    pipeline: &MotionPipeline,
    csv: bool,
) -> Result<BakedLine, String> {
    feats.check_finite().map_err(|e| e.to_string())?;
    let clip = MotionClip::from_features(pipeline, &feats.data).map_err(|e| e.to_string())?;
    let poses = pipeline.inverse(&feats.data, Default::default()).map_err(|e| e.to_string())?;
    let files = LineFiles {
        glb: format!("{}.glb", line.id),
        bvh: format!("{}.bvh", line.id),
        csv: csv.then(|| format!("{}.csv", line.id)),
    };
    let write = |name: &str, bytes: &[u8]| -> Result<(), String> {
        let path = out.join(name);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        std::fs::write(&path, bytes).map_err(|e| format!("{}: {e}", path.display()))
    };
    write(&files.glb, &crate::gltf::clip_glb(&clip, &line.id))?;
    write(&files.bvh, pipeline.to_bvh(&poses).to_text().as_bytes())?;
    if let Some(name) = &files.csv {
        let text: String = (0..feats.frames)
            .map(|f| feats.frame(f).iter().map(|v| format!("{v:.6}")).collect::<Vec<_>>().join(",") + "\n")
            .collect();
        write(name, text.as_bytes())?;
    }
    Ok(BakedLine {
        id: line.id.clone(),
        source: line.source.clone(),
        speaker: line.spec.speaker.clone(),
        persona: line.spec.persona.clone(),
        seed: line.seed,
        steps: line.steps,
        frames: feats.frames,
        fps: feats.fps,
        duration: feats.frames as f64 / feats.fps,
        key: key.to_owned(),
        files,
    })
}

/// Generates lines with the same steps together (one batch when the model can, on the model's
/// grid for that count, [`GestureGenerator::grid_for_steps`]), smoothed like the offline path; returns each line's
/// features or why not.
fn generate(
    model: &dyn GestureGenerator,
    pipeline: &MotionPipeline,
    lines: &[&Prepared],
    eta: f64,
    settle: bool,
) -> Vec<Result<GestureFeatures, String>> {
    let Some(steps) = lines.first().map(|l| l.steps) else { return Vec::new() };
    let options = SamplerOptions::new(SamplerKind::Ddim { steps, eta, grid: model.grid_for_steps(steps) });
    let waves: Vec<Result<persona_gestor_model::audio::Waveform, String>> = lines
        .iter()
        .map(|l| {
            l.audio
                .as_ref()
                .map_err(Clone::clone)
                .and_then(|_| read_pcm(&l.path)?.to_waveform().map_err(|e| e.to_string()))
        })
        .collect();
    // Each line's steering (rest in its pauses, its cues): a line whose cues cannot be played
    // fails alone.
    let waves: Vec<Result<(persona_gestor_model::audio::Waveform, Steer), String>> = waves
        .into_iter()
        .zip(lines)
        .map(|(w, l)| {
            let w = w?;
            let steer = crate::line_cues::line_steer(model, Some(pipeline), &w, &l.script, settle)
                .map_err(|e| format!("{}: {e}", l.source))?;
            Ok((w, steer))
        })
        .collect();
    let mut go = |_: &persona_gestor_model::sampler::StepEvent<'_>| ControlFlow::Continue(());
    let smoothing = model.default_smoothing();
    if lines.len() > 1 && waves.iter().all(Result::is_ok) {
        let items: Vec<(&persona_gestor_model::audio::Waveform, u64)> =
            waves.iter().zip(lines).filter_map(|(w, l)| w.as_ref().ok().map(|(w, _)| (w, l.seed))).collect();
        let steers: Vec<Steer> = waves.iter().filter_map(|w| w.as_ref().ok().map(|(_, s)| s.clone())).collect();
        if let Some(Ok(stream)) = model.stream_batch_steered(&items, options, &steers) {
            let plan = ChunkPlan { first: OFFLINE_CHUNK, max: OFFLINE_CHUNK };
            let mut batch = SmoothedBatch::new(stream, model.motion_channels(), smoothing, plan);
            let mut out: Vec<GestureFeatures> = lines
                .iter()
                .map(|_| GestureFeatures {
                    frames: 0,
                    channels: model.motion_channels(),
                    fps: model.fps(),
                    data: Vec::new(),
                })
                .collect();
            while !batch.is_done() {
                match batch.next_chunk(&mut go) {
                    Ok(chunks) => {
                        for (o, c) in out.iter_mut().zip(chunks) {
                            o.frames += c.frames;
                            o.data.extend(c.data);
                        }
                    }
                    Err(e) => return lines.iter().map(|_| Err(e.to_string())).collect(),
                }
            }
            return out.into_iter().map(Ok).collect();
        }
    }
    waves
        .into_iter()
        .zip(lines)
        .map(|(w, l)| {
            let (w, steer) = w?;
            let mut f = model.generate_steered(&w, options, l.seed, &steer, &mut go).map_err(|e| e.to_string())?;
            if let Some((win, order)) = smoothing {
                persona_gestor_motion::filter::savgol_smooth(&mut f.data, f.channels, win, order);
            }
            Ok(f)
        })
        .collect()
}

/// Runs (this shard of) a bake.
pub fn run(opts: &BakeOptions) -> Result<BakeSummary, BakeError> {
    if opts.steps == 0 {
        return Err(BakeError::Input("0 DDIM steps (a line needs at least 1)".into()));
    }
    let (base, specs) = read_input(&opts.input)?;
    let root =
        opts.asset_root.clone().unwrap_or_else(|| if opts.input.is_dir() { opts.input.clone() } else { base.clone() });
    let device = Device::flex();
    let model = open_generator_with_student(&opts.checkpoint, opts.wavlm.as_deref(), device, &opts.model)?;
    let pipe_path = opts.checkpoint.with_extension("pipeline.json");
    let pipeline = MotionPipeline::load(&pipe_path).map_err(|e| BakeError::Input(e.to_string()))?;
    if pipeline.dim() != model.motion_channels() {
        return Err(BakeError::Input(format!(
            "pipeline has {} features, the model {}",
            pipeline.dim(),
            model.motion_channels()
        )));
    }
    let mut ckpt = blake3::Hasher::new();
    ckpt.update(hash_file(&opts.checkpoint)?.as_bytes());
    let config = opts.checkpoint.with_extension("json");
    if config.exists() {
        ckpt.update(hash_file(&config)?.as_bytes());
    }
    // A distilled student beside the checkpoint makes the ≤ 4-step lines: it is part of the model.
    let student = student_path(&opts.checkpoint);
    if student.exists() && opts.model.student {
        ckpt.update(hash_file(&student)?.as_bytes());
        ckpt.update(hash_file(&student.with_extension("json"))?.as_bytes());
    }
    let info = BakeInfo {
        checkpoint: opts.checkpoint.display().to_string(),
        checkpoint_hash: hex(ckpt.finalize()),
        pipeline_hash: hex(hash_file(&pipe_path)?),
        eta: opts.eta,
        smoothing: model.default_smoothing(),
    };
    let lines: Vec<Prepared> = specs.into_iter().map(|s| prepare(&base, &root, s, opts, &info)).collect();
    let mut ids = BTreeSet::new();
    if let Some(dup) = lines.iter().find(|l| !ids.insert(l.id.clone())) {
        return Err(BakeError::Input(format!("line `{}` is listed twice", dup.id)));
    }
    let assignment = shard::assign(
        &lines
            .iter()
            .map(|l| (l.id.clone(), l.audio.as_ref().map_or_else(|_| l.id.clone(), |(_, k)| k.clone()), l.seconds()))
            .collect::<Vec<_>>(),
        opts.shard.count,
    );
    let mine: Vec<&Prepared> = lines.iter().filter(|l| assignment.get(&l.id) == Some(&opts.shard.index)).collect();
    std::fs::create_dir_all(&opts.out).map_err(|e| BakeError::Output(format!("{}: {e}", opts.out.display())))?;
    let manifest_path =
        opts.out.join(if opts.shard.count == 1 { "manifest.json".to_owned() } else { opts.shard.manifest_name() });
    // What an earlier bake left: reused where the key and the files still match.
    let mut previous: BTreeMap<String, BakedLine> = BTreeMap::new();
    for path in [opts.out.join("manifest.json"), manifest_path.clone()] {
        if let Ok(m) = manifest::load(&path) {
            previous.extend(m.lines.into_iter().map(|l| (l.id.clone(), l)));
        }
    }
    let mut summary =
        BakeSummary { elsewhere: lines.len() - mine.len(), manifest: manifest_path.clone(), ..BakeSummary::default() };
    let mut baked = Vec::new();
    let mut todo: Vec<&Prepared> = Vec::new();
    for l in mine {
        match &l.audio {
            Err(e) => summary.failed.push((l.id.clone(), e.clone())),
            Ok((_, key)) => match previous.get(&l.id) {
                Some(p) if &p.key == key && files_exist(&opts.out, &p.files, opts.csv) => {
                    baked.push(p.clone());
                    summary.cached += 1;
                }
                _ => todo.push(l),
            },
        }
    }
    // Similar lengths batch well; the order is stable, so reruns batch the same way.
    todo.sort_by(|a, b| (a.steps, a.seconds().to_bits(), &a.id).cmp(&(b.steps, b.seconds().to_bits(), &b.id)));
    let bar =
        if opts.progress { indicatif::ProgressBar::new(todo.len() as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} lines, {per_sec}, eta {eta} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    // Groups of lines with the same steps, run as batches; `jobs` threads take the next group
    // as they come free. Every line's clip is the one it gets alone, so neither the grouping
    // nor the thread count changes a file.
    let mut groups: Vec<&[&Prepared]> = Vec::new();
    let mut i = 0;
    while i < todo.len() {
        let steps = todo[i].steps;
        let n = todo[i..].iter().take(opts.batch.max(1)).take_while(|l| l.steps == steps).count();
        groups.push(&todo[i..i + n]);
        i += n;
    }
    let started = Instant::now();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    let jobs = opts
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from))
        .clamp(1, groups.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                loop {
                    let g = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(group) = groups.get(g) else { break };
                    let made: Vec<(String, Result<BakedLine, String>)> = group
                        .iter()
                        .zip(generate(model.as_ref(), &pipeline, group, opts.eta, opts.settle_pauses))
                        .map(|(l, f)| {
                            let key = l.audio.as_ref().map(|(_, k)| k.as_str()).unwrap_or_default();
                            (l.id.clone(), f.and_then(|f| write_line(&opts.out, l, key, &f, &pipeline, opts.csv)))
                        })
                        .collect();
                    bar.inc(made.len() as u64);
                    if let Ok(mut r) = results.lock() {
                        r.push((g, made));
                    }
                }
            });
        }
    });
    let mut results = results.into_inner().unwrap_or_default();
    results.sort_by_key(|(g, _)| *g);
    for (id, r) in results.into_iter().flat_map(|(_, made)| made) {
        match r {
            Ok(b) => {
                summary.done += 1;
                summary.motion_seconds += b.duration;
                baked.push(b);
            }
            Err(e) => summary.failed.push((id, e)),
        }
    }
    bar.finish_and_clear();
    summary.seconds = started.elapsed().as_secs_f64();
    let manifest = BakeManifest {
        schema: SCHEMA_VERSION,
        bake: info,
        shard: (opts.shard.count > 1).then_some(opts.shard),
        expected: ids.into_iter().collect(),
        lines: baked,
    };
    manifest::save(&manifest, &manifest_path)?;
    Ok(summary)
}

fn files_exist(out: &Path, files: &LineFiles, csv: bool) -> bool {
    out.join(&files.glb).is_file()
        && out.join(&files.bvh).is_file()
        && (!csv || files.csv.as_ref().is_some_and(|c| out.join(c).is_file()))
}

/// What a merge found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MergeReport {
    /// Shard manifests read.
    pub shards: usize,
    /// Lines merged.
    pub lines: usize,
    /// Expected lines no shard baked.
    pub missing: Vec<String>,
    /// Lines more than one shard baked.
    pub duplicates: Vec<String>,
}

/// Whether two shards used the same model and settings (the checkpoint's path may differ
/// between machines; its hash may not).
fn same_model(a: &BakeInfo, b: &BakeInfo) -> bool {
    a.checkpoint_hash == b.checkpoint_hash
        && a.pipeline_hash == b.pipeline_hash
        && a.eta.to_bits() == b.eta.to_bits()
        && a.smoothing == b.smoothing
}

/// Joins the shard manifests in `out` into `out/manifest.json`.
pub fn merge(out: &Path) -> Result<MergeReport, BakeError> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(out)
        .map_err(|e| BakeError::Input(format!("{}: {e}", out.display())))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("manifest.shard-") && n.ends_with(".json"))
        })
        .collect();
    paths.sort();
    if paths.is_empty() {
        return Err(BakeError::Input(format!("{}: no shard manifest (manifest.shard-*-of-*.json)", out.display())));
    }
    let shards: Vec<BakeManifest> = paths.iter().map(|p| manifest::load(p)).collect::<Result<_, _>>()?;
    let first = &shards[0];
    if let Some(odd) = shards.iter().find(|m| {
        !same_model(&m.bake, &first.bake)
            || m.expected != first.expected
            || m.shard.map(|s| s.count) != first.shard.map(|s| s.count)
    }) {
        return Err(BakeError::Input(format!(
            "shard manifests of different bakes (model, settings or lines differ): {:?} vs {:?}",
            first.shard, odd.shard
        )));
    }
    let mut by_id: BTreeMap<String, BakedLine> = BTreeMap::new();
    let mut report = MergeReport { shards: shards.len(), ..MergeReport::default() };
    for m in &shards {
        for l in &m.lines {
            if by_id.insert(l.id.clone(), l.clone()).is_some() {
                report.duplicates.push(l.id.clone());
            }
        }
    }
    report.missing = first.expected.iter().filter(|id| !by_id.contains_key(*id)).cloned().collect();
    report.lines = by_id.len();
    let merged = BakeManifest {
        schema: SCHEMA_VERSION,
        bake: first.bake.clone(),
        shard: None,
        expected: first.expected.clone(),
        lines: by_id.into_values().collect(),
    };
    manifest::save(&merged, &out.join("manifest.json"))?;
    Ok(report)
}
