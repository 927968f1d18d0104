//! `persona-gestor inspect FILE`: what a WAV, BVH, checkpoint, pipeline, config or bake
//! manifest is, checked by the same loaders the game and the CLI use. Modders and build
//! scripts run it on assets before shipping them; a file that would not load gives the loader's
//! typed error.

use std::path::Path;

use burn::tensor::Device;
use persona_gestor_model::audio::{MODEL_SAMPLE_RATE, decode_wav_pcm};
use persona_gestor_model::net::PersonaGestorConfig;
use persona_gestor_model::open_generator;
use persona_gestor_model::weights::read_weights;
use persona_gestor_model::{ModelError, ModelOptions};
use persona_gestor_motion::bake::BakeManifest;
use persona_gestor_motion::{Bvh, MotionError, MotionPipeline};

/// Why a file did not pass.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum InspectError {
    /// The file could not be read at all.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Audio, weights or a config the model's loaders refuse.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A BVH or pipeline the motion crate refuses.
    #[error(transparent)]
    Motion(#[from] MotionError),
    /// A JSON file that is none of ours, or a manifest of another schema.
    #[error("{0}")]
    Json(String),
    /// An extension this command does not know.
    #[error("{0}: not a .wav, .bvh, .safetensors, .ckpt or .json file")]
    Unknown(String),
}

/// What a file is: one `key: value` line each.
pub fn inspect(path: &Path) -> Result<Vec<(String, String)>, InspectError> {
    let name = path.file_name().map(|n| n.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    let read = || std::fs::read(path).map_err(|source| InspectError::Io { path: path.display().to_string(), source });
    let kv = |k: &str, v: String| (k.to_owned(), v);
    match ext.as_str() {
        "wav" => {
            let pcm = decode_wav_pcm(std::io::Cursor::new(read()?))?;
            let wave = pcm.to_waveform()?;
            let peak = pcm.interleaved.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let mean = pcm.interleaved.iter().map(|&v| f64::from(v)).sum::<f64>() / pcm.interleaved.len() as f64;
            Ok(vec![
                kv("kind", "WAV audio".into()),
                kv("sample rate", format!("{} Hz", pcm.sample_rate)),
                kv("channels", pcm.channels.to_string()),
                kv("duration", format!("{:.3} s", pcm.seconds())),
                kv("peak", format!("{peak:.3}{}", if peak >= 0.999 { " (clipped)" } else { "" })),
                kv("dc offset", format!("{mean:.4}")),
                kv("model input", format!("{} samples at {MODEL_SAMPLE_RATE} Hz mono", wave.samples().len())),
            ])
        }
        "bvh" => {
            let text = String::from_utf8(read()?)
                .map_err(|e| InspectError::Json(format!("{}: not UTF-8 text: {e}", path.display())))?;
            let bvh = Bvh::parse(&text).map_err(MotionError::from)?;
            Ok(vec![
                kv("kind", "BVH motion".into()),
                kv("joints", bvh.skeleton.len().to_string()),
                kv("channels", bvh.skeleton.joints.iter().map(|j| j.channels.len()).sum::<usize>().to_string()),
                kv("frames", bvh.frames.len().to_string()),
                kv("fps", format!("{:.3}", bvh.fps())),
                kv("duration", format!("{:.3} s", bvh.frames.len() as f64 * bvh.frame_time)),
            ])
        }
        "safetensors" | "ckpt" | "pt" | "pth" => {
            let tensors = read_weights(path)?;
            let params: usize = tensors.values().map(|t| t.data.len()).sum();
            let mut out = vec![
                kv("kind", "checkpoint".into()),
                kv("tensors", tensors.len().to_string()),
                kv("parameters", params.to_string()),
            ];
            drop(tensors);
            let model = open_generator(path, None, Device::flex(), &ModelOptions::default())?;
            out.push(kv("loads", format!("yes: {} features at {} fps", model.motion_channels(), model.fps())));
            let pipe = path.with_extension("pipeline.json");
            if pipe.exists() {
                let p = MotionPipeline::load(&pipe)?;
                p.validate().map_err(|e| InspectError::Json(format!("{}: {e}", pipe.display())))?;
                if p.dim() != model.motion_channels() {
                    return Err(InspectError::Json(format!(
                        "{}: {} features, the model {}",
                        pipe.display(),
                        p.dim(),
                        model.motion_channels()
                    )));
                }
                out.push(kv("pipeline", format!("{} ({} joints, matches)", pipe.display(), p.skeleton.len())));
            } else {
                out.push(kv("pipeline", format!("none beside it ({} is needed to play it)", pipe.display())));
            }
            Ok(out)
        }
        "json" => {
            let text = String::from_utf8(read()?)
                .map_err(|e| InspectError::Json(format!("{}: not UTF-8 text: {e}", path.display())))?;
            if name.ends_with(".pipeline.json") {
                let p = MotionPipeline::from_json(&text)?;
                p.validate().map_err(|e| InspectError::Json(format!("{}: {e}", path.display())))?;
                return Ok(vec![
                    kv("kind", "motion pipeline".into()),
                    kv("features", p.dim().to_string()),
                    kv("joints", p.skeleton.len().to_string()),
                    kv("fps", format!("{}", p.config.fps)),
                ]);
            }
            let value: serde_json::Value =
                serde_json::from_str(&text).map_err(|e| InspectError::Json(format!("{}: {e}", path.display())))?;
            if value.get("schema").is_some() && value.get("lines").is_some() {
                let m = BakeManifest::from_json(&text)
                    .map_err(|e| InspectError::Json(format!("{}: bake manifest: {e}", path.display())))?;
                let seconds: f64 = m.lines.iter().map(|l| l.duration).sum();
                return Ok(vec![
                    kv("kind", format!("bake manifest (schema {})", m.schema)),
                    kv("lines", format!("{} of {} expected", m.lines.len(), m.expected.len())),
                    kv("motion", format!("{seconds:.1} s")),
                    kv("checkpoint", m.bake.checkpoint),
                ]);
            }
            let cfg: PersonaGestorConfig = serde_json::from_value(value).map_err(|e| {
                InspectError::Json(format!("{}: not a pipeline, config or bake manifest: {e}", path.display()))
            })?;
            Ok(vec![kv("kind", "network config".into()), kv("config", serde_json::to_string(&cfg).unwrap_or_default())])
        }
        _ => Err(InspectError::Unknown(path.display().to_string())),
    }
}
