//! The egui debug panel: jobs queued and running, latency of recent jobs, DDIM steps, seed
//! policy, and a skate meter per speaker. Toggle with F9 (see [`GesturePanel`]).

use bevy::prelude::*;
use bevy_egui::{EguiContexts, EguiPlugin, EguiPrimaryContextPass, egui};

use crate::engine::source::EngineStatus;
use crate::foot::FootSkate;
use crate::jobs::GestureJobs;
use crate::settings::{GestureSettings, SeedPolicy, StepGrid, check_base};
use crate::speaker::{Speaker, SpeakerState};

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

/// Adds the panel (requires `EguiPlugin`, which the game adds), drawn in
/// `EguiPrimaryContextPass` while [`GesturePanel::open`]; its key toggles it in `Update`.
/// A part whose plugin is disabled (the engine's state, the jobs, the skate meters) is left
/// out.
///
/// Disabled (or without the `debug-panel` feature), there is no panel; nothing else changes.
#[derive(Debug, Clone, Copy, Default)]
pub struct GesturePanelPlugin;

impl Plugin for GesturePanelPlugin {
    fn build(&self, app: &mut App) {
        app.init_resource::<GesturePanel>();
        app.add_systems(Update, toggle_panel);
        app.add_systems(EguiPrimaryContextPass, draw_panel.run_if(|p: Res<GesturePanel>| p.open));
    }

    fn finish(&self, app: &mut App) {
        check_base(app, "GesturePanelPlugin");
        if !app.is_plugin_added::<EguiPlugin>() {
            log::warn!(
                "GesturePanelPlugin: EguiPlugin is not added, so the debug panel will not show; add bevy_egui::EguiPlugin::default()"
            );
        }
    }
}

fn toggle_panel(keys: Option<Res<ButtonInput<KeyCode>>>, mut panel: ResMut<GesturePanel>) {
    if keys.is_some_and(|k| k.just_pressed(panel.toggle)) {
        panel.open = !panel.open;
    }
}

/// Speakers as the panel lists them (the skate readout only with the foot check).
type PanelSpeakers<'w, 's> =
    Query<'w, 's, (Entity, Option<&'static Name>, &'static SpeakerState, Option<&'static FootSkate>), With<Speaker>>;

fn draw_panel(
    mut contexts: EguiContexts,
    status: Option<Res<EngineStatus>>,
    jobs: Option<Res<GestureJobs>>,
    mut settings: ResMut<GestureSettings>,
    speakers: PanelSpeakers,
) -> Result {
    let ctx = contexts.ctx_mut()?;
    // Docked to the top-left corner, out of the way of the scene.
    egui::Window::new("Persona-Gestor")
        .anchor(egui::Align2::LEFT_TOP, [8.0, 8.0])
        .default_width(260.0)
        .resizable(false)
        .show(ctx, |ui| {
            if let Some(status) = &status {
                let engine = match &**status {
                    EngineStatus::Loading => "loading".to_owned(),
                    EngineStatus::Ready => "ready".to_owned(),
                    EngineStatus::Failed(e) => format!("failed: {e}"),
                };
                ui.label(format!("engine: {engine}"));
            }
            if let Some(jobs) = &jobs {
                ui.label(format!("jobs: {} queued, {} running", jobs.queued(), jobs.running()));
                for (id, entity, done, total) in jobs.progress() {
                    ui.label(format!("  job {id} ({entity}): {done}/{total} frames"));
                }
                if let Some(last) = jobs.history.back() {
                    let mean = jobs.history.iter().map(|r| r.latency).sum::<f32>() / jobs.history.len() as f32;
                    ui.label(format!(
                        "first motion: last {:.0} ms, mean {:.0} ms over {}",
                        1e3 * last.latency,
                        1e3 * mean,
                        jobs.history.len()
                    ));
                }
            }
            ui.add(egui::Slider::new(&mut settings.ddim_steps, 1..=100).text("DDIM steps"));
            egui::ComboBox::from_label("grid").selected_text(format!("{:?}", settings.grid)).show_ui(ui, |ui| {
                for g in [StepGrid::Auto, StepGrid::Strided, StepGrid::Truncated] {
                    ui.selectable_value(&mut settings.grid, g, format!("{g:?}"));
                }
            });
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
                    SpeakerState::Queued { .. } => "queued".to_owned(),
                    SpeakerState::Generating { .. } => "generating".to_owned(),
                    SpeakerState::Playing(p) => {
                        let (have, total) = p.frames();
                        let mut what = format!("speaking ({have}/{total} frames, {} late)", p.late_chunks());
                        // The line's cues; the one pulling now is marked.
                        for cue in p.cues() {
                            let Ok(at) = cue.seconds(None) else { continue };
                            let t = f64::from(p.time());
                            let on =
                                t >= at - cue.ease_seconds() && t <= at + cue.hold_seconds() + cue.ease_out_seconds();
                            what += &format!("{} {}@{at:.1}", if on { " ▶" } else { "" }, cue.kind.name());
                        }
                        what
                    }
                    _ => "idle".to_owned(),
                };
                ui.label(format!("{label}: {what}"));
                let Some(skate) = skate else { continue };
                let frac = (skate.mean_skate_speed / settings.skate_speed.max(1e-3)).clamp(0.0, 1.0);
                ui.add(egui::ProgressBar::new(frac).text(format!(
                    "skate {:.2} m/s, {:.0}% frames",
                    skate.mean_skate_speed,
                    100.0 * skate.ratio()
                )));
            }
        });
    Ok(())
}
