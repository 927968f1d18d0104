//! The held-out lines (audio and the teacher's motion) and what the metrics read from clips:
//! joint positions, the channels FGD compares and its windows.

use std::path::{Path, PathBuf};

use persona_gestor_model::ModelError;
use persona_gestor_model::audio::{Waveform, load_wav};
use persona_gestor_motion::rotation::Vec3;
use persona_gestor_motion::{Bvh, MotionClip, MotionPipeline};

/// Frames per FGD window (3 s at 20 fps).
pub const FGD_WINDOW: usize = 60;

/// One evaluated line.
pub(crate) struct Line {
    pub(crate) wav: PathBuf,
    pub(crate) persona: String,
    pub(crate) audio: Waveform,
    /// Teacher features at 20 fps (scaled).
    pub(crate) teacher: Vec<f32>,
}

fn read_csv(path: &Path) -> Result<Vec<(PathBuf, String)>, ModelError> {
    let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io { path: path.to_owned(), source })?;
    let dir = path.parent().unwrap_or(Path::new("."));
    Ok(text
        .lines()
        .skip(1)
        .filter_map(|l| l.split_once(','))
        .map(|(f, p)| (dir.join(f.trim()), p.trim().to_owned()))
        .collect())
}

pub(crate) fn positions(pipe: &MotionPipeline, data: &[f32]) -> Result<Vec<Vec<Vec3>>, ModelError> {
    let clip = MotionClip::from_features(pipe, data).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    let poses = clip.to_poses(Default::default());
    Ok(poses.iter().map(|p| pipe.skeleton.forward_kinematics(p).positions).collect())
}

/// The lines listed in `dir/metadata.csv`, each with its audio and its teacher's features.
pub(crate) fn load_lines(dir: &Path, pipe: &MotionPipeline) -> Result<Vec<Line>, ModelError> {
    let mut lines = Vec::new();
    for (wav, persona) in read_csv(&dir.join("metadata.csv"))? {
        let audio = load_wav(&wav)?;
        let bvh = Bvh::load(&wav.with_extension("bvh")).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
        let clip = pipe.transform(&bvh).map_err(|e| ModelError::InvalidInput(e.to_string()))?.remove(0);
        lines.push(Line { wav, persona, audio, teacher: clip.data });
    }
    if lines.is_empty() {
        return Err(ModelError::InvalidInput(format!("{} lists no line", dir.join("metadata.csv").display())));
    }
    Ok(lines)
}

/// Mean and (sample) standard deviation; the deviation is 0 for fewer than two values.
pub(crate) fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n.max(1.0);
    let sd = if v.len() < 2 { 0.0 } else { (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() };
    (mean, sd)
}

/// Standard deviation (in the checkpoint's standardised features, 1 over its training data)
/// below which a channel does not move in the reference.
const STILL_CHANNEL: f64 = 1e-3;

/// The feature channels FGD compares: those that move in the reference clips. A checkpoint fit
/// on other data can keep a channel the reference never moves (root velocity, where only its
/// own training takes step); divided by the reference's ~0 spread it swamps the distance (FGD
/// 4e7 measured, against 1.2e3 on the raw windows).
pub(crate) fn moving_channels<'a>(clips: impl Iterator<Item = &'a [f32]>, dim: usize) -> Vec<usize> {
    let (mut n, mut sum, mut sq) = (0usize, vec![0.0f64; dim], vec![0.0f64; dim]);
    for clip in clips {
        for frame in clip.chunks_exact(dim) {
            n += 1;
            for (c, &v) in frame.iter().enumerate() {
                sum[c] += f64::from(v);
                sq[c] += f64::from(v) * f64::from(v);
            }
        }
    }
    let n = n.max(1) as f64;
    (0..dim).filter(|&c| (sq[c] / n - (sum[c] / n).powi(2)).max(0.0).sqrt() > STILL_CHANNEL).collect()
}

/// Frames [T·dim] reduced to the channels `keep`: [T·keep.len()].
pub(crate) fn select_channels(data: &[f32], dim: usize, keep: &[usize]) -> Vec<f32> {
    if keep.len() == dim {
        return data.to_vec();
    }
    data.chunks_exact(dim).flat_map(|f| keep.iter().map(move |&c| f[c])).collect()
}

/// Windows in f64, for the raw-feature Fréchet distance.
pub(super) fn to_f64(windows: &[Vec<f32>]) -> Vec<Vec<f64>> {
    windows.iter().map(|w| w.iter().map(|&v| f64::from(v)).collect()).collect()
}

pub(crate) fn to_windows(data: &[f32], dim: usize) -> Vec<Vec<f32>> {
    let w = FGD_WINDOW * dim;
    data.chunks(w).filter(|c| c.len() == w).map(<[f32]>::to_vec).collect()
}
