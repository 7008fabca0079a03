//! Seamless transitions (issue 21) through a real subscriber: every whole state the server
//! publishes between the old and the new converged lightmap, rebuilt from f32 frames, keeps
//! each texel within 30% of the brighter end of [old, new] (invariant 7), and the streamed
//! `rms_lux` stays within 0.5–2× of the true RMS error of that state against the new
//! lightmap while more than 1% of the initial error is left. Two edits of the cornell demo: a
//! box moved 0.45 m and turned, and the ceiling light turned 0.3 rad. Before the states were
//! kept between old and new, the turned light measured 0.41 here and its estimate 0.32 of the
//! true error at the last state.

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

/// One whole state a subscriber saw: its worst excursion, its true RMS error against the
/// new lightmap (lx) and the `rms_lux` streamed with it.
struct Seen {
    worst: f64,
    rms: f64,
    estimate: f64,
}

/// What a subscriber saw of one transition: every whole state, the RMS error of the old
/// lightmap, and the converged new one (luminance per texel).
struct Seeing {
    seen: Vec<Seen>,
    initial: f64,
    new: Vec<f64>,
}

/// Applies `edit` to a converged server, its steps keeping states between old and new or
/// not (`settings.seamless`), and measures every whole state a subscriber saw until the
/// new lightmap converged.
async fn transition(edit: Value, seamless: bool) -> Seeing {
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
    let r = editor
        .request(json!({"type": "settings", "id": "s", "seamless": seamless}))
        .await;
    assert_eq!(r["seamless"], json!(seamless), "{r}");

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
                states.push((luminances(m), m.estimate["rms_lux"].as_f64().unwrap()));
                moving |= !m.converged();
            }
            moving && m.converged()
        })
        .await;
    assert_eq!(viewer.mirror.gaps, 0);
    let new = states.last().unwrap().0.clone();
    let transition = Transition::of_luminances(&old, &new);
    // The lightmapped texels: those lit in either end (the page's unused texels are 0).
    let lit: Vec<usize> = (0..new.len())
        .filter(|&i| old[i] > 0.0 || new[i] > 0.0)
        .collect();
    let rms = |s: &[f64]| {
        (lit.iter().map(|&i| (s[i] - new[i]).powi(2)).sum::<f64>() / lit.len() as f64).sqrt()
    };
    let seen = states
        .iter()
        .map(|(s, estimate)| Seen {
            worst: transition.measure_luminances(s).worst,
            rms: rms(s),
            estimate: *estimate,
        })
        .collect();
    server.stop().await;
    Seeing {
        seen,
        initial: rms(&old),
        new,
    }
}

/// Asserts issue 21's bars on a transition.
fn assert_seamless(name: &str, seeing: &Seeing) {
    let (seen, initial) = (&seeing.seen, seeing.initial);
    assert!(
        seen.len() >= 2,
        "{name}: intermediate states were published"
    );
    for (k, s) in seen.iter().enumerate() {
        println!(
            "{name}: state {k}: worst excursion {:.3}, RMS error {:.3} lx ({:.1}% of {initial:.3}), estimate {:.3} lx",
            s.worst,
            s.rms,
            100.0 * s.rms / initial,
            s.estimate
        );
        assert!(
            s.worst <= BAR,
            "{name}: state {k} of {} takes a texel {:.3} of its brighter end outside [old, new]",
            seen.len(),
            s.worst
        );
        if s.rms > 0.01 * initial {
            let ratio = s.estimate / s.rms;
            assert!(
                (0.5..=2.0).contains(&ratio),
                "{name}: state {k}: estimate {:.3} lx against a true RMS error of {:.3} lx \
                 ({ratio:.2}×)",
                s.estimate,
                s.rms
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_moved_box_stays_between_its_old_and_new_light() {
    // The short box from (0.4, 0.3, 0.35), turned −0.3 rad, to 0.45 m away, turned 0.2 rad.
    let q = Quat::from_rotation_y(0.2);
    let edit = json!({"type": "edit", "id": "move", "edit": {
        "edit": "move_object", "object": 6,
        "transform": {"translation": [0.45, 0.3, -0.1], "rotation": [q.x, q.y, q.z, q.w]}}});
    assert_seamless("box move", &transition(edit, true).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_turned_light_stays_between_its_old_and_new_light() {
    // The ceiling light, pointing down, tilted 0.3 rad about X (as the engine bench does).
    let q = Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2) * Quat::from_rotation_x(0.3);
    let edit = json!({"type": "edit", "id": "turn", "edit": {
        "edit": "modify_light", "light": 0, "change": {"rotation": [q.x, q.y, q.z, q.w]}}});
    let seamless = transition(edit.clone(), true).await;
    assert_seamless("light rotation", &seamless);
    // Without the between-keeping (`"seamless": false`, `--direct-transitions`) the states
    // on the way may stray, but the lightmap it converges to is the same, bit for bit.
    let direct = transition(edit, false).await;
    let worst = |s: &Seeing| s.seen.iter().map(|s| s.worst).fold(0.0, f64::max);
    println!(
        "light rotation: worst excursion {:.3} seamless, {:.3} direct, over {} and {} states",
        worst(&seamless),
        worst(&direct),
        seamless.seen.len(),
        direct.seen.len()
    );
    assert!(
        direct.seen.len() >= 2,
        "direct: intermediate states were published"
    );
    assert!(
        direct
            .new
            .iter()
            .zip(&seamless.new)
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "the direct and seamless transitions converged to different lightmaps"
    );
}
