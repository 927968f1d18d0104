//! What the page's app and the model in its Web Worker say to each other. A message is a
//! JSON header and, for audio and motion, a typed array beside it (samples as `f32`, frames
//! as `f64`: every number crosses exactly, so a clip made in the worker is the clip the
//! engine would have made in the page). Both ends are this crate, so the JSON is only ever
//! read by serde; a message that does not parse is a typed error, never a panic.

use std::sync::Arc;

use bevy_persona_gestor::{DialogueClip, EngineRequest, GestureError, LineChunk};
use persona_gestor_model::ChunkPlan;
use persona_gestor_model::audio::Pcm;
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_motion::cue::Cue;
use persona_gestor_motion::{ClipFrame, Quat};
use serde::{Deserialize, Serialize};

/// A message that could not be read.
#[derive(Debug, thiserror::Error)]
pub enum WireError {
    /// The header is not a message of this version.
    #[error("unreadable message: {0}")]
    Header(#[from] serde_json::Error),
    /// The numbers beside it do not fit what the header says.
    #[error("message data: {0}")]
    Data(String),
}

/// From the page to the worker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ToWorker {
    /// Start a line; its interleaved samples come beside the header.
    Start(StartLine),
    /// Stop a line (it was cancelled or dropped); nothing more is sent about it.
    Cancel {
        /// The line.
        id: u32,
    },
}

/// A line to start: the request, less its audio (sent beside).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StartLine {
    /// The page's name for the line.
    pub id: u32,
    /// The audio's channels and rate.
    pub channels: usize,
    /// Frames per second of the audio.
    pub sample_rate: u32,
    /// The rest of the request, as in [`EngineRequest`].
    pub seed: u64,
    /// DDIM steps.
    pub steps: usize,
    /// The grid they visit, if not the model's own.
    pub grid: Option<TimestepGrid>,
    /// DDIM η.
    pub eta: f64,
    /// Foot lock baked into the clip.
    pub foot_lock: bool,
    /// How the line is cut into chunks.
    pub chunks: ChunkPlan,
    /// Script cues.
    pub cues: Vec<Cue>,
    /// Word start times, seconds.
    pub word_times: Option<Vec<f64>>,
    /// Rest in the line's pauses.
    pub settle_pauses: bool,
}

impl StartLine {
    /// The header for `request` (its samples go beside it: [`StartLine::samples`]).
    pub fn of(id: u32, request: &EngineRequest) -> Self {
        let pcm = &request.audio.pcm;
        Self {
            id,
            channels: pcm.channels,
            sample_rate: pcm.sample_rate,
            seed: request.seed,
            steps: request.steps,
            grid: request.grid,
            eta: request.eta,
            foot_lock: request.foot_lock,
            chunks: request.chunks,
            cues: request.cues.to_vec(),
            word_times: request.word_times.as_deref().map(<[f64]>::to_vec),
            settle_pauses: request.settle_pauses,
        }
    }

    /// The samples that go beside the header.
    pub fn samples(request: &EngineRequest) -> &[f32] {
        &request.audio.pcm.interleaved
    }

    /// The request again, with the samples that came beside it (decoded as the page would).
    pub fn request(self, samples: Vec<f32>) -> Result<EngineRequest, GestureError> {
        let pcm = Pcm { interleaved: samples, channels: self.channels, sample_rate: self.sample_rate };
        Ok(EngineRequest {
            audio: Arc::new(DialogueClip::from_pcm(pcm)?),
            seed: self.seed,
            steps: self.steps,
            grid: self.grid,
            eta: self.eta,
            foot_lock: self.foot_lock,
            chunks: self.chunks,
            cues: self.cues.into(),
            word_times: self.word_times.map(Into::into),
            settle_pauses: self.settle_pauses,
        })
    }
}

/// From the worker to the page.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum FromWorker {
    /// The model is loaded: lines are generated from now on.
    Ready {
        /// Milliseconds the load took in the worker.
        load_ms: f64,
    },
    /// The model could not be loaded: every line fails with this.
    Unavailable {
        /// Why.
        error: String,
    },
    /// The next frames of a line; the frames come beside ([`encode_frames`]).
    Chunk {
        /// The line.
        id: u32,
        /// Frames of the whole line.
        total_frames: usize,
        /// Frame rate.
        fps: f64,
        /// Frames in this chunk.
        frames: usize,
        /// Denoising updates done for the line so far.
        steps_done: usize,
        /// Milliseconds from the worker taking the line to this chunk.
        made_ms: f64,
    },
    /// The line is complete.
    Done {
        /// The line.
        id: u32,
    },
    /// The line failed.
    Failed {
        /// The line.
        id: u32,
        /// The error, as the engine said it.
        error: String,
        /// Whether it was a cancellation.
        cancelled: bool,
    },
}

impl FromWorker {
    /// The failure message for `id` of `error`.
    pub fn failed(id: u32, error: &GestureError) -> Self {
        Self::Failed { id, error: error.to_string(), cancelled: matches!(error, GestureError::Cancelled) }
    }
}

/// Numbers per frame for a skeleton of `joints`: a quaternion per joint, then root height,
/// velocity (x, z) and yaw rate.
pub fn frame_len(joints: usize) -> usize {
    4 * joints + 4
}

/// A chunk's frames as numbers, frame after frame.
pub fn encode_frames(frames: &[ClipFrame]) -> Vec<f64> {
    let mut out = Vec::with_capacity(frames.first().map_or(0, |f| frame_len(f.rotations.len())) * frames.len());
    for f in frames {
        for q in &f.rotations {
            out.extend([q.w, q.x, q.y, q.z]);
        }
        out.extend([f.root_height, f.velocity[0], f.velocity[1], f.yaw_rate]);
    }
    out
}

/// [`encode_frames`]' numbers back as `frames` frames of `joints` joints.
pub fn decode_frames(data: &[f64], joints: usize, frames: usize) -> Result<Vec<ClipFrame>, WireError> {
    let n = frame_len(joints);
    if data.len() != n * frames {
        return Err(WireError::Data(format!(
            "{} numbers for {frames} frames of {joints} joints ({n} each)",
            data.len()
        )));
    }
    Ok(data
        .chunks_exact(n)
        .map(|f| {
            let (rot, rest) = f.split_at(4 * joints);
            ClipFrame {
                rotations: rot.chunks_exact(4).map(|q| Quat { w: q[0], x: q[1], y: q[2], z: q[3] }).collect(),
                root_height: rest[0],
                velocity: [rest[1], rest[2]],
                yaw_rate: rest[3],
            }
        })
        .collect())
}

/// A chunk message's chunk, its frames read from `data`.
pub fn chunk_of(
    total_frames: usize,
    fps: f64,
    frames: usize,
    joints: usize,
    data: &[f64],
) -> Result<LineChunk, WireError> {
    Ok(LineChunk { total_frames, fps, frames: decode_frames(data, joints, frames)? })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(k: f64, joints: usize) -> ClipFrame {
        ClipFrame {
            rotations: (0..joints)
                .map(|j| Quat { w: 0.1 * k + j as f64, x: f64::MIN_POSITIVE, y: -0.0, z: 1.0 / 3.0 + k })
                .collect(),
            root_height: 0.93 + k,
            velocity: [1e-300, -2.5],
            yaw_rate: std::f64::consts::PI * k,
        }
    }

    #[test]
    fn frames_cross_exactly() {
        let frames: Vec<_> = (0..5).map(|k| frame(k as f64, 3)).collect();
        let data = encode_frames(&frames);
        assert_eq!(data.len(), 5 * frame_len(3));
        let back = decode_frames(&data, 3, 5).unwrap();
        // Bit for bit, signed zero included.
        for (a, b) in frames.iter().zip(&back) {
            assert_eq!(a, b);
            assert!(b.rotations[0].y.is_sign_negative());
        }
    }

    #[test]
    fn frames_that_do_not_fit_are_an_error() {
        let data = encode_frames(&[frame(0.0, 3)]);
        assert!(matches!(decode_frames(&data, 4, 1), Err(WireError::Data(_))));
        assert!(matches!(decode_frames(&data[1..], 3, 1), Err(WireError::Data(_))));
        assert!(matches!(decode_frames(&data, 3, 2), Err(WireError::Data(_))));
        assert_eq!(decode_frames(&[], 3, 0).unwrap(), Vec::new());
    }

    #[test]
    fn a_request_crosses_whole() {
        let pcm = Pcm {
            interleaved: (0..9600).map(|i| (i as f32 * 0.01).sin() * 0.3).collect(),
            channels: 2,
            sample_rate: 48_000,
        };
        let request = EngineRequest {
            audio: Arc::new(DialogueClip::from_pcm(pcm).unwrap()),
            seed: u64::MAX - 7,
            steps: 6,
            grid: Some(TimestepGrid::for_steps(6, TimestepGrid::Truncated)),
            eta: 0.5,
            foot_lock: true,
            chunks: ChunkPlan { first: 7, max: 33 },
            cues: vec![Cue::new(persona_gestor_motion::CueKind::Nod, 0.05)].into(),
            word_times: Some(vec![0.0, 0.04].into()),
            settle_pauses: false,
        };
        let json = serde_json::to_string(&ToWorker::Start(StartLine::of(9, &request))).unwrap();
        let ToWorker::Start(line) = serde_json::from_str(&json).unwrap() else { panic!("{json}") };
        assert_eq!(line.id, 9);
        let back = line.request(StartLine::samples(&request).to_vec()).unwrap();
        assert_eq!(back.audio.pcm, request.audio.pcm);
        assert_eq!(back.audio.model_input.samples(), request.audio.model_input.samples());
        assert_eq!(
            (back.seed, back.steps, back.grid, back.eta, back.foot_lock, back.chunks, back.settle_pauses),
            (
                request.seed,
                request.steps,
                request.grid,
                request.eta,
                request.foot_lock,
                request.chunks,
                request.settle_pauses
            )
        );
        assert_eq!(back.cues, request.cues);
        assert_eq!(back.word_times, request.word_times);
    }

    #[test]
    fn bad_messages_are_errors() {
        for bad in
            ["", "{", r#"{"kind": "start"}"#, r#"{"kind": "launch", "id": 1}"#, r#"{"kind": "cancel", "id": -1}"#]
        {
            assert!(serde_json::from_str::<ToWorker>(bad).map_err(WireError::from).is_err(), "{bad}");
            assert!(serde_json::from_str::<FromWorker>(bad).is_err(), "{bad}");
        }
        // Audio the plugin refuses comes back as the plugin's error.
        let line = StartLine {
            id: 1,
            channels: 0,
            sample_rate: 16_000,
            seed: 0,
            steps: 4,
            grid: None,
            eta: 0.0,
            foot_lock: false,
            chunks: ChunkPlan { first: 10, max: 40 },
            cues: Vec::new(),
            word_times: None,
            settle_pauses: true,
        };
        assert!(line.request(vec![0.0; 16]).is_err());
    }
}
