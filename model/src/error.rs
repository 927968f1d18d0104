//! Typed errors of the model crate.

use std::path::PathBuf;

/// Everything that can go wrong between a WAV file and a gesture clip.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// The audio holds no samples at all.
    #[error("audio is empty")]
    EmptyAudio,
    /// The audio is shorter than the model can condition on.
    #[error("audio is {got_seconds:.3} s long; the model needs at least {min_seconds:.3} s")]
    AudioTooShort {
        /// Length of the audio given.
        got_seconds: f64,
        /// The model's minimum.
        min_seconds: f64,
    },
    /// A sample is NaN or infinite.
    #[error("audio sample {index} is not finite ({value})")]
    NonFiniteSample {
        /// Index of the first bad sample (after downmixing to mono).
        index: usize,
        /// Its value.
        value: f32,
    },
    /// The audio is longer than the cap ([`AudioLimits::max_seconds`](crate::audio::AudioLimits)).
    #[error("audio is over {max_seconds:.0} s long (at least {got_seconds:.1} s); the cap is AudioLimits::max_seconds")]
    AudioTooLong {
        /// How much was found before reading stopped (at least this long).
        got_seconds: f64,
        /// The cap.
        max_seconds: f64,
    },
    /// The sample rate is outside the range speech is recorded at.
    #[error("sample rate {rate} Hz is outside {min}..={max} Hz")]
    SampleRateOutOfRange {
        /// The file's rate.
        rate: u32,
        /// Lowest accepted.
        min: u32,
        /// Highest accepted.
        max: u32,
    },
    /// No channels, or more than the cap.
    #[error("{channels} channels (1..={max} accepted)")]
    ChannelCount {
        /// The file's channel count.
        channels: usize,
        /// Most accepted.
        max: usize,
    },
    /// The WAV format is valid but not one we decode.
    #[error("unsupported audio format: {0}")]
    UnsupportedAudio(String),
    /// The file is not a readable WAV.
    #[error("corrupt or unreadable audio: {0}")]
    CorruptAudio(String),
    /// Resampling failed inside rubato.
    #[error("resampling failed: {0}")]
    Resample(String),
    /// A weight file lacks tensors, has extra ones, or has them in the wrong shape.
    #[error("weights in {source_name} do not match the model:\n{}", problems.join("\n"))]
    WeightMismatch {
        /// File or archive the weights came from.
        source_name: String,
        /// One line per missing, unexpected or mis-shaped tensor.
        problems: Vec<String>,
    },
    /// A weight file declares more tensor data than its size allows (checked before reading).
    #[error(
        "{path} declares {declared} bytes of tensors (as f32); a file of its size may declare at most {limit} (weights::TORCH_DECLARED_PER_FILE_BYTE)"
    )]
    WeightsTooLarge {
        /// The file.
        path: PathBuf,
        /// Bytes its tensors would take as f32.
        declared: u64,
        /// The cap for its size.
        limit: u64,
    },
    /// A weight or config file could not be parsed.
    #[error("cannot read {path}: {reason}")]
    BadFile {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// A configuration is inconsistent.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// Inputs of a call disagree with each other or with the model.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// The network produced NaN or infinity (bad weights, or a numerical blow-up).
    #[error("the model produced a non-finite value at frame {frame}")]
    NonFiniteOutput {
        /// The first frame holding one.
        frame: usize,
    },
    /// Generation was cancelled between two denoising steps.
    #[error("generation cancelled")]
    Cancelled,
    /// Plain I/O.
    #[error("i/o error on {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

/// Result alias for the crate.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;
