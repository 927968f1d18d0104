//! The synthetic persona corpus: espeak-ng speech for several personas, paired with motion
//! from a procedural gesture teacher, written in BEAT's layout so one reader serves both.

pub mod personas;
pub mod teacher;
pub mod voices;

use std::io::Write;
use std::path::{Path, PathBuf};

use persona_gestor_model::ModelError;
use persona_gestor_model::audio::{Waveform, load_wav};
use persona_gestor_motion::Bvh;

pub use personas::{PERSONAS, Persona, TEXT_BANK};
pub use voices::{Engine, Voice, read_pool};

/// The persona called `name`, or a typed error listing the names there are.
pub fn persona(name: &str) -> Result<&'static Persona, ModelError> {
    PERSONAS.iter().find(|p| p.name == name).ok_or_else(|| {
        let names: Vec<&str> = PERSONAS.iter().map(|p| p.name).collect();
        ModelError::InvalidInput(format!("no persona `{name}` (there are {})", names.join(", ")))
    })
}

/// The teacher's motion for any speech (`persona-gestor teach`): the procedural teacher needs
/// only the audio, so every recording has a reference motion to score a network against.
/// `wave` is any [`Waveform`] (already 16 kHz mono); the clip is at
/// [`teacher::TEACHER_FPS`], deterministic for a given `(wave, persona, seed)`.
pub fn teach_wave(wave: &Waveform, persona: &Persona, seed: u64) -> Bvh {
    let (skeleton, poses) = teacher::teach(wave.samples(), persona, seed);
    Bvh::from_poses(skeleton, &poses, 1.0 / teacher::TEACHER_FPS)
}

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
    /// Voices to speak with instead of the personas' own (empty: each persona's espeak-ng
    /// voice): each take of a persona is spoken by one of the pool's voices of that persona,
    /// drawn from the seed (a persona with none keeps its own voice).
    pub voices: Vec<Voice>,
    /// Takes of several sentences with pauses between them (`None`: one sentence a take,
    /// with only the synthesiser's own short silences).
    pub pauses: Option<PausePlan>,
}

impl CorpusSpec {
    /// One sentence a take, each persona in its own voice.
    pub fn new(out: PathBuf, sentences: Vec<String>, seed: u64, session: u32) -> Self {
        Self { out, sentences, seed, session, voices: Vec::new(), pauses: None }
    }
}

/// How [`CorpusSpec::pauses`] joins sentences into takes. Take i of a persona is sentences
/// i, i + 1, … (up to `max_sentences`, wrapping), with silence before, between and after
/// them, so the teacher's rests and the settling into them are in the data: a network trained
/// on single sentences never sees a pause longer than a breath.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PausePlan {
    /// Most sentences in one take (at least 1).
    pub max_sentences: usize,
    /// Longest silence between two sentences, seconds (the shortest is 0.4 s).
    pub max_gap: f64,
    /// Share of the takes whose every other sentence is spoken by another persona's voice (a
    /// second speaker taking turns; the take is still animated as its own persona).
    pub turns: f64,
}

impl Default for PausePlan {
    fn default() -> Self {
        Self { max_sentences: 3, max_gap: 5.0, turns: 0.3 }
    }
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

/// Speaks `text` with espeak-ng into `wav` in `persona`'s own voice.
pub fn speak(persona: &Persona, text: &str, wav: &Path) -> Result<(), ModelError> {
    own_voice(persona).speak(text, wav)
}

/// The persona's own espeak-ng voice.
fn own_voice(persona: &Persona) -> Engine {
    Engine::Espeak { voice: persona.voice.to_owned(), pitch: persona.pitch, rate: persona.rate }
}

/// The voice of take `i` of persona `k`: one of the pool's for that persona, drawn from `seed`,
/// or the persona's own.
fn voice_for(spec: &CorpusSpec, k: usize, i: usize, salt: u64) -> Engine {
    let mine: Vec<&Voice> = spec.voices.iter().filter(|v| v.persona == k).collect();
    if mine.is_empty() {
        return own_voice(&PERSONAS[k]);
    }
    let draw = persona_gestor_model::noise::mix64(spec.seed ^ salt ^ ((k as u64) << 40) ^ (i as u64));
    mine[(draw % mine.len() as u64) as usize].engine.clone()
}

/// Speaks one take's audio (16 kHz): the sentence, or under a [`PausePlan`] several with
/// silences between them.
fn take_audio(spec: &CorpusSpec, k: usize, i: usize, scratch: &Path) -> Result<Vec<f32>, ModelError> {
    let say = |engine: &Engine, text: &str| -> Result<Vec<f32>, ModelError> {
        engine.speak(text, scratch)?;
        Ok(load_wav(scratch)?.samples().to_vec())
    };
    let main = voice_for(spec, k, i, 0);
    let Some(plan) = spec.pauses else { return say(&main, &spec.sentences[i]) };
    let mut rng =
        persona_gestor_model::noise::Xoshiro::new(spec.seed ^ 0x05EE_D0F9_A05E ^ ((k as u64) << 32) ^ i as u64);
    let count = 1 + rng.below(plan.max_sentences.max(1));
    let other = (k + 1 + rng.below(PERSONAS.len() - 1)) % PERSONAS.len();
    let turns = rng.uniform() < plan.turns;
    let second = voice_for(spec, other, i, 1);
    let silence = |seconds: f64| vec![0.0f32; (seconds * 16_000.0) as usize];
    let mut audio = silence(2.0 * rng.uniform());
    for n in 0..count {
        if n > 0 {
            audio.extend(silence(0.4 + (plan.max_gap - 0.4).max(0.0) * rng.uniform()));
        }
        let engine = if turns && n % 2 == 1 { &second } else { &main };
        audio.extend(say(engine, &spec.sentences[(i + n) % spec.sentences.len()])?);
    }
    audio.extend(silence(3.0 * rng.uniform()));
    Ok(audio)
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
            if spec.voices.is_empty() && spec.pauses.is_none() {
                speak(persona, text, &wav)?;
            } else {
                let scratch = dir.join(format!("{stem}.part.wav"));
                let audio = take_audio(spec, k, i, &scratch);
                std::fs::remove_file(&scratch).ok();
                crate::wav::write_wav(&wav, &audio?, 16_000, 1)?;
            }
            let wave = load_wav(&wav)?;
            let seed = spec.seed ^ ((k as u64) << 32) ^ (i as u64).wrapping_mul(0x9E37_79B9);
            teach_wave(&wave, persona, seed).save(&bvh).map_err(io(&bvh))?;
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
