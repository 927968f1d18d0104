//! The synthetic persona corpus: espeak-ng speech for several personas, paired with motion
//! from a procedural gesture teacher, written in BEAT's layout so one reader serves both.

pub mod personas;
pub mod teacher;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use persona_gestor_model::ModelError;
use persona_gestor_model::audio::load_wav;
use persona_gestor_motion::Bvh;

pub use personas::{PERSONAS, Persona, TEXT_BANK};

/// What to generate.
#[derive(Debug, Clone)]
pub struct CorpusSpec {
    /// Output folder.
    pub out: PathBuf,
    /// Sentences; each persona speaks each one.
    pub sentences: Vec<String>,
    /// Base seed.
    pub seed: u64,
    /// Session number in the file names (BEAT's `<speaker>_<name>_<session>_<i>_<i>`): a second
    /// session written into the same folder, with other sentences or another seed, adds its
    /// takes beside the first's.
    pub session: u32,
}

/// One written take.
#[derive(Debug, Clone, PartialEq)]
pub struct CorpusTake {
    /// The WAV file.
    pub wav: PathBuf,
    /// The BVH file.
    pub bvh: PathBuf,
    /// Persona name.
    pub persona: String,
}

/// Speaks `text` with espeak-ng into `wav`.
pub fn speak(persona: &Persona, text: &str, wav: &Path) -> Result<(), ModelError> {
    let status = Command::new("espeak-ng")
        .args(["-v", persona.voice, "-p", &persona.pitch.to_string(), "-s", &persona.rate.to_string(), "-w"])
        .arg(wav)
        .arg(text)
        .status()
        .map_err(|e| {
            ModelError::InvalidConfig(format!(
                "espeak-ng could not run ({e}); install it with `apt-get install espeak-ng`"
            ))
        })?;
    if status.success() { Ok(()) } else { Err(ModelError::InvalidConfig(format!("espeak-ng failed on {text:?}"))) }
}

/// Writes the corpus: `<out>/<k>/<k>_<persona>_<session>_<i>_<i>.{wav,bvh}` and
/// `<out>/metadata.csv` (`file,persona`), which keeps the rows of other files already listed
/// there (another session's takes) and lists each of this spec's once. Deterministic for a
/// given spec.
pub fn write_corpus(spec: &CorpusSpec) -> Result<Vec<CorpusTake>, ModelError> {
    let io = |path: &Path| {
        let path = path.to_owned();
        move |source| ModelError::Io { path: path.clone(), source }
    };
    std::fs::create_dir_all(&spec.out).map_err(io(&spec.out))?;
    let mut takes = Vec::new();
    for (k, persona) in PERSONAS.iter().enumerate() {
        let dir = spec.out.join((k + 1).to_string());
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        for (i, text) in spec.sentences.iter().enumerate() {
            let stem = format!("{}_{}_{}_{}_{}", k + 1, persona.name, spec.session, i + 1, i + 1);
            let wav = dir.join(format!("{stem}.wav"));
            let bvh = dir.join(format!("{stem}.bvh"));
            speak(persona, text, &wav)?;
            let wave = load_wav(&wav)?;
            let seed = spec.seed ^ ((k as u64) << 32) ^ (i as u64).wrapping_mul(0x9E37_79B9);
            let (skeleton, poses) = teacher::teach(wave.samples(), persona, seed);
            Bvh::from_poses(skeleton, &poses, 1.0 / teacher::TEACHER_FPS).save(&bvh).map_err(io(&bvh))?;
            takes.push(CorpusTake { wav, bvh, persona: persona.name.to_owned() });
        }
    }
    let meta = spec.out.join("metadata.csv");
    let rows: Vec<String> = takes
        .iter()
        .map(|t| format!("{},{}", t.wav.strip_prefix(&spec.out).unwrap_or(&t.wav).display(), t.persona))
        .collect();
    // Rows of other takes already listed stay (another session's), in their order, first.
    let kept: Vec<String> = match std::fs::read_to_string(&meta) {
        Ok(text) => text
            .lines()
            .skip(1)
            .filter(|l| !l.trim().is_empty() && !rows.iter().any(|r| r.split(',').next() == l.split(',').next()))
            .map(str::to_owned)
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(ModelError::Io { path: meta, source: e }),
    };
    let mut f = std::fs::File::create(&meta).map_err(io(&meta))?;
    writeln!(f, "file,persona").map_err(io(&meta))?;
    for row in kept.iter().chain(&rows) {
        writeln!(f, "{row}").map_err(io(&meta))?;
    }
    Ok(takes)
}
