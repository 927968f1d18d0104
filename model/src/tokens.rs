//! The audio token grid every local extractor shares (WavLM's geometry): token k covers
//! samples [320k, 320k + 400) at 16 kHz, 50 tokens a second.

/// Window length in samples (25 ms).
pub const WINDOW: usize = 400;
/// Hop in samples (20 ms).
pub const HOP: usize = 320;
