//! Seamless transitions (issue 21) through a real subscriber: every whole state the server
//! publishes between the old and the new converged lightmap, rebuilt from f32 frames, keeps
//! each texel within 30% of the brighter end of [old, new] on a box moved 0.45 m and turned
//! in the cornell demo (without the moved-object preview: 0.74). A turned light does not
//! hold this bar yet (0.41: its direct light lands before the indirect light that cancels
//! it on some walls; docs/architecture.md, "Not built yet").

mod server_support;

use glam::Quat;
use kiln::lightmap::transition::Transition;
use kiln::scene::demo;
use kiln::server::{start, ServeOptions};
use serde_json::{json, Value};
use server_support::*;

/// The bar of issue 21: no texel more than this share of the brighter end outside
/// [old, new].
const BAR: f64 = 0.30;

fn options() -> ServeOptions {
    let mut s = settings();
    // Finer than the other server tests: the moved box gets texels of its own to keep.
    s.atlas.texels_per_metre = 8.0;
    let mut o = ServeOptions::new(demo::cornell(), "demo:cornell", s);
    // Small steps: more whole states between the two ends.
    o.pacing.step_updates = 4;
    o
}

/// Every texel's luminance (lx) in the mirror's pages.
fn luminances(m: &Mirror) -> Vec<f64> {
    m.pages
        .iter()
        .flat_map(|(_, _, t)| t.iter())
        .map(|v| 0.2126 * v[0] as f64 + 0.7152 * v[1] as f64 + 0.0722 * v[2] as f64)
        .collect()
}

/// Applies `edit` to a converged server and returns the worst excursion of any whole state
/// a subscriber saw until the new lightmap converged, and how many states that was.
async fn worst_excursion(edit: Value) -> (f64, usize) {
    let server = start(options()).await.unwrap();
    let addr = server.addr;
    let mut editor = Client::connect(addr).await;
    editor.hello("editor", Some(&server.token)).await;
    let mut viewer = Client::connect(addr).await;
    viewer.hello("viewer", None).await;
    let r = viewer
        .subscribe(json!({"type": "subscribe", "id": 1, "encoding": "f32"}))
        .await;
    assert_eq!(r["type"], "subscribed", "{r}");
    let health = wait_converged(addr).await;
    let seq = health["seq"].as_u64().unwrap();
    viewer
        .pump_until(|m| m.at == Some(seq) && m.converged())
        .await;
    let old = luminances(&viewer.mirror);

    let ack = editor.request(edit).await;
    assert_eq!(ack["type"], "ack", "{ack}");
    // Every whole state from here until the server says converged again.
    let mut states = Vec::new();
    let mut last = Some(seq);
    let mut moving = false;
    viewer
        .pump_until(|m| {
            if m.at.is_some() && m.at != last {
                last = m.at;
                states.push(luminances(m));
                moving |= !m.converged();
            }
            moving && m.converged()
        })
        .await;
    assert_eq!(viewer.mirror.gaps, 0);
    let new = states.last().unwrap().clone();
    let transition = Transition::of_luminances(&old, &new);
    let worst = states
        .iter()
        .map(|s| transition.measure_luminances(s).worst)
        .fold(0.0, f64::max);
    server.stop().await;
    (worst, states.len())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_moved_box_stays_between_its_old_and_new_light() {
    // The short box from (0.4, 0.3, 0.35), turned −0.3 rad, to 0.45 m away, turned 0.2 rad.
    let q = Quat::from_rotation_y(0.2);
    let (worst, states) = worst_excursion(json!({"type": "edit", "id": "move", "edit": {
        "edit": "move_object", "object": 6,
        "transform": {"translation": [0.45, 0.3, -0.1], "rotation": [q.x, q.y, q.z, q.w]}}}))
    .await;
    assert!(states >= 2, "intermediate states were published ({states})");
    assert!(
        worst <= BAR,
        "worst excursion {worst:.3} over {states} states"
    );
}
