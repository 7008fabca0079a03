//! Probe placement: a calculation point inside geometry (inside a box, or on the floor under
//! one) or on the back of a surface gets no value but its reason, from the baked lights and
//! from the lightmap alike; an open point reads as before. Through the bake CLI's CSV and the
//! server's probe reply as well.

mod server_support;

use glam::Vec3;
use kiln::accumulate::Backend;
use kiln::engine::{Engine, ProbeRefusal, StepBudget};
use kiln::scene::demo;
use serde_json::json;
use server_support::*;

/// A point with its normal, and what reading it from the lights and from the lightmap
/// refuses (None: it reads).
type Case = ((Vec3, Vec3), Option<ProbeRefusal>, Option<ProbeRefusal>);

fn points() -> Vec<Case> {
    let up = Vec3::Y;
    vec![
        // (point, normal), from the lights, from the lightmap.
        ((Vec3::new(0.0, 0.0, 0.8), up), None, None),
        ((Vec3::new(0.0, 0.0, 0.0), up), None, None),
        (
            (Vec3::new(-0.35, 0.6, -0.3), up),
            Some(ProbeRefusal::InsideGeometry),
            Some(ProbeRefusal::InsideGeometry),
        ),
        (
            (Vec3::new(0.4, 0.0, 0.35), up),
            Some(ProbeRefusal::InsideGeometry),
            Some(ProbeRefusal::InsideGeometry),
        ),
        (
            (Vec3::new(0.0, 0.0, 0.0), -up),
            Some(ProbeRefusal::BackOfSurface),
            Some(ProbeRefusal::BackOfSurface),
        ),
        (
            (Vec3::new(0.0, 1.0, 0.0), up),
            None,
            Some(ProbeRefusal::NoSurface),
        ),
    ]
}

#[test]
fn points_inside_geometry_or_behind_a_surface_are_refused_with_the_reason() {
    let mut engine = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
    engine
        .run_to_convergence(StepBudget::default(), 100_000)
        .unwrap();
    let cases = points();
    let pts: Vec<(Vec3, Vec3)> = cases.iter().map(|c| c.0).collect();
    let lights = engine.read_probes(&pts, false);
    let lightmap = engine.read_probes(&pts, true);
    let raw = engine.probe_lights(&pts);
    for (((pt, want_lights, want_lightmap), got_l), (got_m, raw)) in
        cases.iter().zip(&lights).zip(lightmap.iter().zip(&raw))
    {
        assert_eq!(
            got_l.err(),
            *want_lights,
            "{pt:?} from the lights: {got_l:?}"
        );
        assert_eq!(
            got_m.err(),
            *want_lightmap,
            "{pt:?} from the lightmap: {got_m:?}"
        );
        if let Ok(v) = got_l {
            assert_eq!(v, raw, "a readable point reads what the lights give");
        }
    }
    // The open floor point is lit, from both sources.
    assert!(lights[0].unwrap().y > 10.0);
    assert!(lightmap[0].unwrap().y > 10.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_probe_reply_says_why_a_point_has_no_value() {
    let server = kiln::server::start(kiln::server::ServeOptions::new(
        demo::cornell(),
        "demo:cornell",
        settings(),
    ))
    .await
    .unwrap();
    wait_converged(server.addr).await;
    let mut c = Client::connect(server.addr).await;
    c.hello("viewer", None).await;
    for source in ["lights", "lightmap"] {
        let r = c
            .request(
                json!({"type": "probe", "id": source, "source": source, "points": [
                {"position": [0.0, 0.0, 0.8], "normal": [0.0, 1.0, 0.0]},
                {"position": [-0.35, 0.6, -0.3], "normal": [0.0, 1.0, 0.0]},
                {"position": [0.0, 0.0, 0.0], "normal": [0.0, -1.0, 0.0]}]}),
            )
            .await;
        assert_eq!(r["type"], "probe_result", "{r}");
        assert!(r["lux"][0][1].as_f64().unwrap() > 10.0, "{r}");
        assert_eq!(
            r["reasons"],
            json!([null, "inside_geometry", "back_of_surface"]),
            "{r}"
        );
        assert_eq!(r["lux"][1], json!(null));
    }
    let body = br#"{"points":[{"position":[-0.35,0.6,-0.3],"normal":[0,1,0]}]}"#;
    let (status, _, body) = http_request(server.addr, "POST", "/probe", body).await;
    assert_eq!(status, 200);
    let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(v["reasons"], json!(["inside_geometry"]), "{v}");
    server.stop().await;
}
