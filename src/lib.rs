#![doc = include_str!("../README.md")]

pub use persona_gestor_model as model;
pub use persona_gestor_motion as motion;

pub mod augment;
pub mod bake;
pub mod cli_parse;
pub mod corpus;
pub mod denoise;
pub mod distill;
pub mod eval;
pub mod gltf;
pub mod inspect;
pub mod line_cues;
pub mod mannequin;
pub mod plot;
pub mod sheet;
pub mod train;
pub mod voices;
pub mod wav;
