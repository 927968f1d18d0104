//! A line's steering for the command line's `generate` and `bake`, as the plugin builds it:
//! rest in the line's pauses (unless turned off), then its script cues (the `LINE.cues.json`
//! beside the WAV, then those given on the command line or in a bake list).

use std::path::Path;

use persona_gestor_model::audio::Waveform;
use persona_gestor_model::steering::{SettlePauses, Steer};
use persona_gestor_model::{GestureGenerator, ModelError};
use persona_gestor_motion::MotionPipeline;
use persona_gestor_motion::cue::{Cue, LineScript, cue_spans};

/// The cues of a line: its sidecar's (beside `wav`, if any), then `extra`; and the sidecar's
/// word timings.
pub fn line_script(wav: &Path, extra: &[Cue]) -> Result<LineScript, ModelError> {
    let mut script =
        LineScript::load_beside(wav).map_err(|e| ModelError::InvalidInput(e.to_string()))?.unwrap_or_default();
    script.cues.extend(extra.iter().cloned());
    Ok(script)
}

/// The steering of `wave` on `model` with the features of `pipeline`: rest in its pauses when
/// `settle`, then `script`'s cues (which win where they overlap a pause). Without a pipeline
/// (an untrained network) nothing can be steered: cues are an error, settling is skipped.
pub fn line_steer(
    model: &dyn GestureGenerator,
    pipeline: Option<&MotionPipeline>,
    wave: &Waveform,
    script: &LineScript,
    settle: bool,
) -> Result<Steer, ModelError> {
    let Some(pipeline) = pipeline else {
        if settle {
            log::warn!("no motion pipeline for the model: its arms are not settled in pauses");
        }
        if !script.cues.is_empty() {
            return Err(ModelError::InvalidInput("script cues need the model's motion pipeline (--pipeline)".into()));
        }
        return Ok(Steer::default());
    };
    let frames = model.frames_for_wave(wave);
    let mut spans = if settle { SettlePauses::default().spans(pipeline, wave.samples(), frames)? } else { Vec::new() };
    if !script.cues.is_empty() {
        spans.extend(
            cue_spans(pipeline, &script.cues, frames, script.words.as_deref())
                .map_err(|e| ModelError::InvalidInput(e.to_string()))?,
        );
    }
    Ok(Steer::new(spans))
}
