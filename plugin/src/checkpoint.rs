//! A checkpoint as an asset: [`EngineSource::Asset`](crate::EngineSource::Asset) names a
//! `.safetensors` file of ours in the game's asset folder, loaded through the `AssetServer`
//! with its `.json` config and `.pipeline.json` beside it, so a game ships its model like any
//! other asset (and an asset pack or processor can provide it). The engine is built from the
//! loaded bytes on a task, as with the bundled model.

use std::sync::Arc;

use bevy::asset::io::Reader;
use bevy::asset::{AssetLoader, LoadContext};
use bevy::prelude::*;

use crate::error::GestureError;

/// A checkpoint of ours: the network's weights, its config and its motion pipeline.
#[derive(Asset, TypePath, Debug, Clone)]
pub struct GestureCheckpoint {
    /// The asset path it came from (for messages).
    pub name: String,
    /// safetensors bytes.
    pub weights: Arc<[u8]>,
    /// The network config (`<name>.json`).
    pub config: String,
    /// The motion pipeline (`<name>.pipeline.json`).
    pub pipeline: String,
}

/// Loads `<name>.safetensors` with `<name>.json` and `<name>.pipeline.json` beside it.
#[derive(Debug, Default, TypePath)]
pub struct GestureCheckpointLoader;

impl AssetLoader for GestureCheckpointLoader {
    type Asset = GestureCheckpoint;
    type Settings = ();
    type Error = GestureError;

    async fn load(
        &self,
        reader: &mut dyn Reader,
        _settings: &(),
        load_context: &mut LoadContext<'_>,
    ) -> Result<GestureCheckpoint, GestureError> {
        let bad = |what: String| GestureError::AssetFailed(what);
        let path = load_context.path().path().to_path_buf();
        let mut weights = Vec::new();
        reader.read_to_end(&mut weights).await.map_err(|e| bad(format!("{}: {e}", path.display())))?;
        let mut beside = async |ext: &str| -> Result<String, GestureError> {
            let p = path.with_extension(ext);
            let bytes =
                load_context.read_asset_bytes(p.clone()).await.map_err(|e| bad(format!("{}: {e}", p.display())))?;
            String::from_utf8(bytes).map_err(|e| bad(format!("{}: {e}", p.display())))
        };
        let config = beside("json").await?;
        let pipeline = beside("pipeline.json").await?;
        Ok(GestureCheckpoint { name: path.display().to_string(), weights: weights.into(), config, pipeline })
    }

    fn extensions(&self) -> &[&str] {
        &["safetensors"]
    }
}
