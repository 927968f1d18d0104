//! The synthetic corpus's personas: a voice (espeak-ng) and a gesture style each.

/// One persona.
#[derive(Debug, Clone, PartialEq)]
pub struct Persona {
    /// Name (the speaker label in file names).
    pub name: &'static str,
    /// espeak-ng voice (`-v`).
    pub voice: &'static str,
    /// espeak-ng pitch 0–99 (`-p`).
    pub pitch: u32,
    /// espeak-ng words per minute (`-s`).
    pub rate: u32,
    /// Gesture amplitude (radians at full energy).
    pub amplitude: f64,
    /// Stroke duration, seconds (smaller is snappier).
    pub stroke: f64,
    /// Minimum gap between beats, seconds.
    pub beat_gap: f64,
    /// Probability that a beat uses the right hand (0 = always left, 1 = always right);
    /// `both` beats are drawn with `two_handed`.
    pub right_handed: f64,
    /// Share of beats made with both hands.
    pub two_handed: f64,
    /// Forearm twist: positive turns palms up, negative palms down.
    pub palm: f64,
    /// Forward lean of the spine, radians.
    pub lean: f64,
    /// Head nod on stressed beats, radians.
    pub nod: f64,
    /// Resting finger curl, radians per joint.
    pub curl: f64,
    /// Idle sway frequency, Hz.
    pub sway: f64,
    /// Chance of a step at a long pause.
    pub step: f64,
}

/// Six personas that differ in voice and in every style axis.
pub const PERSONAS: [Persona; 6] = [
    Persona { name: "mira", voice: "en-gb+f3", pitch: 65, rate: 165, amplitude: 0.55, stroke: 0.35, beat_gap: 0.35, right_handed: 0.8, two_handed: 0.2, palm: 0.6, lean: 0.05, nod: 0.12, curl: 0.2, sway: 0.35, step: 0.15 },
    Persona { name: "bram", voice: "en-us+m3", pitch: 38, rate: 140, amplitude: 0.3, stroke: 0.5, beat_gap: 0.6, right_handed: 0.5, two_handed: 0.6, palm: -0.5, lean: -0.06, nod: 0.05, curl: 0.7, sway: 0.2, step: 0.05 },
    Persona { name: "odo", voice: "en-sc+m7", pitch: 30, rate: 120, amplitude: 0.4, stroke: 0.6, beat_gap: 0.7, right_handed: 0.3, two_handed: 0.3, palm: 0.2, lean: 0.15, nod: 0.2, curl: 0.4, sway: 0.15, step: 0.02 },
    Persona { name: "lena", voice: "en-us+f4", pitch: 72, rate: 185, amplitude: 0.75, stroke: 0.25, beat_gap: 0.25, right_handed: 0.6, two_handed: 0.4, palm: 0.9, lean: 0.0, nod: 0.08, curl: 0.1, sway: 0.5, step: 0.3 },
    Persona { name: "tomas", voice: "en-gb+m1", pitch: 48, rate: 155, amplitude: 0.45, stroke: 0.4, beat_gap: 0.45, right_handed: 0.05, two_handed: 0.15, palm: -0.2, lean: 0.08, nod: 0.15, curl: 0.5, sway: 0.3, step: 0.1 },
    Persona { name: "ines", voice: "en-us+f2", pitch: 58, rate: 150, amplitude: 0.6, stroke: 0.45, beat_gap: 0.5, right_handed: 0.9, two_handed: 0.05, palm: 0.3, lean: -0.03, nod: 0.25, curl: 0.3, sway: 0.25, step: 0.2 },
];

/// Sentences spoken in the training corpus (held-out evaluation passes its own file).
pub const TEXT_BANK: &[&str] = &[
    "Well met, traveller. The road north is closed until the storm passes.",
    "I told him twice already, but he never listens to a word I say.",
    "The market opens at dawn, so you had better be there early.",
    "Have you seen the lights over the hills? Nobody knows what they are.",
    "If you bring me three wolf pelts, I will make it worth your while.",
    "My brother built this bridge with his own hands, stone by stone.",
    "No, no, no. That is not how we do things around here.",
    "The harvest was good this year, better than anyone expected.",
    "Listen carefully, because I am only going to explain this once.",
    "She left for the city and never came back. Not even a letter.",
    "You want the truth? The truth is that the mine was never safe.",
    "Take the left path at the old oak, then follow the river downstream.",
    "We could use someone like you. Someone who asks fewer questions.",
    "It is a fine sword, but the balance is all wrong for a fighter your size.",
    "When I was young, the winters were longer and the summers were kinder.",
    "Honestly, I think the mayor is hiding something in that cellar.",
    "Three coins for the room, two for the meal, and the stable is free.",
    "Do not touch that. It belonged to my grandmother.",
    "The guards change at midnight. That is your chance, if you want it.",
    "I have been waiting all morning. What took you so long?",
    "Look at this map. The village is here, and the ruins are over there.",
    "Some say the lake is haunted. I say the fish are just clever.",
    "Every spring the river floods, and every spring we rebuild.",
    "You should rest. You look like you have not slept in days.",
    "The recipe is simple: flour, water, salt, and a great deal of patience.",
    "I am not angry. I am disappointed, and that is much worse.",
    "Bring the cart around to the back. Quietly, if you can manage it.",
    "There were five of them, maybe six, all wearing grey cloaks.",
    "Thank you, truly. I do not know what I would have done without you.",
    "The bells ring twice for a wedding and once for a funeral.",
    "Keep your voice down. The walls in this place have ears.",
    "If the weather holds, we sail tomorrow at first light.",
    "What a day. First the goat escaped, then the roof started leaking.",
    "I can teach you, but it will take years, not weeks.",
    "Over there, behind the mill. That is where they found the key.",
    "He said he would pay on Friday. It is Monday now.",
    "Every tool has its purpose, and every purpose has its tool.",
    "Go on, try it. The worst that can happen is you fall in the mud.",
    "The old king had three daughters, and each one ruled a different valley.",
    "I remember the night the tower burned. The whole sky turned orange.",
];
