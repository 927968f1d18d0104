//! The egui debug panel: jobs queued and running, latency of recent jobs, DDIM steps, seed
//! policy, and a skate meter per speaker. Toggle with F9 (see [`GesturePanel`]).

use bevy::prelude::*;
use bevy_egui::{EguiContexts, EguiPlugin, EguiPrimaryContextPass, egui};

use crate::jobs::GestureJobs;
use crate::settings::{GestureSettings, SeedPolicy};
use crate::speaker::{FootSkate, Speaker, SpeakerState};

/// Panel visibility and its toggle key.
#[derive(Resource, Debug, Clone)]
pub struct GesturePanel {
    /// Shown.
    pub open: bool,
    /// Key that toggles it.
    pub toggle: KeyCode,
}

impl Default for GesturePanel {
    fn default() -> Self {
        Self { open: true, toggle: KeyCode::F9 }
    }
}

/// Adds the panel (requires `EguiPlugin`, which the game adds).
#[derive(Debug, Clone, Copy, Default)]
pub struct GesturePanelPlugin;

impl Plugin for GesturePanelPlugin {
    fn build(&self, app: &mut App) {
        app.init_resource::<GesturePanel>();
        app.add_systems(Update, toggle_panel);
        app.add_systems(EguiPrimaryContextPass, draw_panel.run_if(|p: Res<GesturePanel>| p.open));
    }

    fn finish(&self, app: &mut App) {
        if !app.is_plugin_added::<EguiPlugin>() {
            log::warn!("GesturePanelPlugin: EguiPlugin is not added, so the debug panel will not show; add bevy_egui::EguiPlugin::default()");
        }
    }
}

fn toggle_panel(keys: Option<Res<ButtonInput<KeyCode>>>, mut panel: ResMut<GesturePanel>) {
    if keys.is_some_and(|k| k.just_pressed(panel.toggle)) {
        panel.open = !panel.open;
    }
}

fn draw_panel(mut contexts: EguiContexts, jobs: Res<GestureJobs>, mut settings: ResMut<GestureSettings>, speakers: Query<(Entity, Option<&Name>, &SpeakerState, &FootSkate), With<Speaker>>) -> Result {
    let ctx = contexts.ctx_mut()?;
    egui::Window::new("Persona-Gestor").default_width(280.0).show(ctx, |ui| {
        ui.label(format!("jobs: {} queued, {} running", jobs.queued(), jobs.running()));
        for (id, entity, done, total) in jobs.progress() {
            ui.label(format!("  job {id} ({entity}): step {done}/{total}"));
        }
        if let Some(last) = jobs.history.back() {
            let mean = jobs.history.iter().map(|r| r.latency).sum::<f32>() / jobs.history.len() as f32;
            ui.label(format!("latency: last {:.2} s, mean {:.2} s over {}", last.latency, mean, jobs.history.len()));
        }
        ui.add(egui::Slider::new(&mut settings.ddim_steps, 1..=100).text("DDIM steps"));
        ui.add(egui::Slider::new(&mut settings.eta, 0.0..=1.0).text("eta"));
        let seed = match settings.seed_policy {
            SeedPolicy::Fixed(s) => format!("fixed {s}"),
            SeedPolicy::PerLine => "per line".into(),
        };
        ui.label(format!("seed: {seed}"));
        ui.checkbox(&mut settings.foot_lock, "foot lock");
        ui.checkbox(&mut settings.root_motion, "root motion");
        ui.separator();
        for (e, name, state, skate) in &speakers {
            let label = name.map_or_else(|| format!("{e}"), |n| n.as_str().to_owned());
            let what = match state {
                SpeakerState::Idle => "idle",
                SpeakerState::Queued { .. } => "queued",
                SpeakerState::Generating { .. } => "generating",
                SpeakerState::Playing(_) => "speaking",
            };
            ui.label(format!("{label}: {what}"));
            let frac = (skate.mean_skate_speed / settings.skate_speed.max(1e-3)).clamp(0.0, 1.0);
            ui.add(egui::ProgressBar::new(frac).text(format!("skate {:.2} m/s, {:.0}% frames", skate.mean_skate_speed, 100.0 * skate.ratio())));
        }
    });
    Ok(())
}
