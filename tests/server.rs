//! The bake server through real websocket clients (tokio-tungstenite) and HTTP: editing and
//! subscribing at once, the rebuilt lightmap equal to the server's bit for bit, gaps detected
//! and resynced, and every reply checked against `proto/schema/server.json`.

mod server_support;

use kiln::scene::demo;
use kiln::server::{start, ServeOptions};
use serde_json::{json, Value};
use server_support::*;

fn options() -> ServeOptions {
    ServeOptions::new(demo::cornell(), "demo:cornell", settings())
}

fn move_short_box(x: f32, id: &str) -> Value {
    json!({"type": "edit", "id": id, "edit": {"edit": "move_object", "object": 6,
        "transform": {"translation": [x, 0.3, 0.35], "rotation": [0.0, -0.149_438_13, 0.0, 0.988_771_1]}}})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn subscribers_rebuild_the_servers_lightmap_bit_for_bit_while_an_editor_edits() {
    let server = start(options()).await.unwrap();
    let addr = server.addr;
    let mut editor = Client::connect(addr).await;
    let welcome = editor.hello("editor", Some(&server.token)).await;
    assert_eq!(welcome["type"], "welcome", "{welcome}");
    assert_eq!(welcome["role"], "editor");

    // Three subscribers: everything in f32; a region in f16; one that loses a frame.
    let mut full = Client::connect(addr).await;
    full.hello("viewer", None).await;
    let r = full
        .subscribe(json!({"type": "subscribe", "id": 1, "encoding": "f32", "tile_estimates": true}))
        .await;
    assert_eq!(r["type"], "subscribed", "{r}");
    assert_eq!(full.mirror.snapshots, 1);
    let mut region = Client::connect(addr).await;
    region.hello("viewer", None).await;
    region
        .subscribe(
            json!({"type": "subscribe", "id": 1, "encoding": "f16", "pages": [0],
            "region": {"x": 0, "y": 0, "width": 10, "height": 10}}),
        )
        .await;
    let mut lossy = Client::connect(addr).await;
    lossy.hello("viewer", None).await;
    lossy
        .subscribe(json!({"type": "subscribe", "id": 1, "encoding": "f32"}))
        .await;
    lossy.mirror.drop_frames = 1;

    // Edits while the first bake is still running, each acknowledged with a new epoch.
    let mut epochs = Vec::new();
    for (i, x) in [0.2f32, 0.0, -0.1, 0.45].iter().enumerate() {
        let ack = editor.request(move_short_box(*x, &format!("m{i}"))).await;
        assert_eq!(ack["type"], "ack", "{ack}");
        epochs.push(ack["epoch"].as_u64().unwrap());
        tokio::time::sleep(std::time::Duration::from_millis(30)).await;
    }
    assert!(epochs.windows(2).all(|w| w[1] == w[0] + 1), "{epochs:?}");
    let ack = editor
        .request(
            json!({"type": "edit", "id": "dim", "edit": {"edit": "modify_light", "light": 0,
            "change": {"intensity": {"lumens": 2000.0}}}}),
        )
        .await;
    assert_eq!(ack["type"], "ack", "{ack}");

    let health = wait_converged(addr).await;
    let seq = health["seq"].as_u64().unwrap();
    for c in [&mut full, &mut region, &mut lossy] {
        c.pump_until(|m| m.at == Some(seq) && m.converged()).await;
    }
    assert!(full.mirror.updates > 0, "deltas came after the snapshot");
    assert_eq!(full.mirror.gaps, 0);
    assert!(lossy.mirror.gaps >= 1, "the dropped frame was noticed");
    assert!(lossy.mirror.snapshots >= 2, "and resynced with a snapshot");

    let (page_seq, served) = server_page(addr, 0).await;
    assert_eq!(page_seq, seq);
    assert!(
        served.iter().flatten().any(|&x| x > 0.0),
        "the lightmap is lit"
    );
    assert!(
        bits(&full.mirror.pages[0].2) == bits(&served),
        "f32 subscriber differs"
    );
    assert!(
        bits(&lossy.mirror.pages[0].2) == bits(&served),
        "resynced subscriber differs"
    );
    // The f16 region subscriber: its tile, to f16 precision (with the frame's scale).
    let (w, _, texels) = &region.mirror.pages[0];
    let width = 64.min(*w) as usize;
    for y in 0..10 {
        for x in 0..10 {
            let (a, b) = (texels[y * *w as usize + x], served[y * *w as usize + x]);
            for c in 0..3 {
                assert!(
                    (a[c] - b[c]).abs() <= b[c].abs() * 1e-3 + 1e-6,
                    "({x},{y}) {a:?} {b:?}"
                );
            }
        }
    }
    // Nothing outside the tiles meeting the region came.
    assert!(texels[width..*w as usize].iter().all(|t| *t == [0.0; 3]) || width == *w as usize);

    // The scene as the protocol lists it: the cornell box's seven objects and its light.
    let scene = editor.request(json!({"type": "scene", "id": "s"})).await;
    assert_eq!(scene["objects"].as_array().unwrap().len(), 7, "{scene}");
    assert_eq!(
        scene["lights"][0]["light"]["intensity"],
        json!({"lumens": 2000.0})
    );
    assert_eq!(
        scene["objects"][6]["transform"]["translation"][0],
        json!(0.45)
    );

    // The scene GLB and probes answer on the same state.
    let (status, _, glb) = http_get(addr, "/scene.glb").await;
    assert_eq!(status, 200);
    let doc = gltf::Gltf::from_slice(&glb).expect("a valid GLB");
    assert!(doc.extensions_used().any(|e| e == "MOZ_lightmap"));
    let probe = editor
        .request(json!({"type": "probe", "id": "p", "points": [
            {"position": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0]}]}))
        .await;
    assert_eq!(probe["type"], "probe_result", "{probe}");
    assert!(probe["lux"][0][1].as_f64().unwrap() > 1.0, "{probe}");
    let (status, _, body) = http_request(
        addr,
        "POST",
        "/probe",
        br#"{"points":[{"position":[0,0,0],"normal":[0,1,0]}],"source":"lightmap"}"#,
    )
    .await;
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    let v: Value = serde_json::from_slice(&body).unwrap();
    assert!(v["lux"][0][1].as_f64().unwrap() > 1.0, "{v}");

    let (status, _, metrics) = http_get(addr, "/metrics").await;
    assert_eq!(status, 200);
    let text = String::from_utf8(metrics).unwrap();
    for name in [
        "kiln_edits_accepted_total 5",
        "kiln_subscribers 3",
        "kiln_converged 1",
        "kiln_edit_ack_seconds_count 5",
    ] {
        assert!(text.contains(name), "metrics lack `{name}`:\n{text}");
    }
    for c in [editor, full, region, lossy] {
        c.close().await;
    }
    server.stop().await;
}

/// An edit batch is one: a bad edit anywhere rejects all of it; created ids come back.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batches_are_all_or_nothing_and_name_created_ids() {
    let server = start(options()).await.unwrap();
    let mut editor = Client::connect(server.addr).await;
    editor.hello("editor", Some(&server.token)).await;
    let material = json!({"edit": "add_material", "material": {"name": "blue",
        "albedo": [0.1, 0.2, 0.7], "emission": [0.0, 0.0, 0.0], "double_sided": false}});
    let bad = json!({"edit": "set_object_material", "object": 99, "slot": 0, "material": 3});
    let r = editor
        .request(json!({"type": "edits", "id": 1, "edits": [material, bad]}))
        .await;
    assert_eq!(
        (r["code"].as_str(), r["field"].as_str()),
        (Some("unknown_id"), Some("edits[1].object")),
        "{r}"
    );
    let h = health(server.addr).await;
    assert_eq!(h["epoch"], 0, "nothing of the batch applied");
    let good = json!({"edit": "set_object_material", "object": 6, "slot": 0, "material": 3});
    let r = editor
        .request(json!({"type": "edits", "id": 2, "edits": [material, good]}))
        .await;
    assert_eq!(r["type"], "ack", "{r}");
    assert_eq!(r["epoch"], 2);
    assert_eq!(r["created"], json!({"materials": [3]}));
    editor.close().await;
    server.stop().await;
}

/// The first bake streams in: a subscriber watching from the start gets the lightmap in
/// several whole updates, the first already lit and not yet converged, before the converged
/// state — not one publication at the end.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_first_bake_streams_in_whole_updates() {
    let mut o = options();
    // Paused until the subscriber is in, so it sees the bake from its first step; one node
    // per step and 256 nodes, so the bake spans several publication intervals (33 ms) even
    // on a fast machine.
    o.pacing.paused = true;
    o.pacing.step_updates = 1;
    o.settings.clusters.budget = 256;
    let server = start(o).await.unwrap();
    let mut viewer = Client::connect(server.addr).await;
    viewer.hello("viewer", None).await;
    viewer
        .subscribe(json!({"type": "subscribe", "id": 1, "encoding": "f32"}))
        .await;
    let total = |m: &Mirror| -> f64 {
        m.pages
            .iter()
            .flat_map(|p| p.2.iter())
            .map(|t| (t[0] + t[1] + t[2]) as f64)
            .sum()
    };
    assert_eq!(total(&viewer.mirror), 0.0, "nothing baked while paused");
    let mut editor = Client::connect(server.addr).await;
    editor.hello("editor", Some(&server.token)).await;
    let r = editor
        .request(json!({"type": "settings", "id": 1, "paused": false}))
        .await;
    assert_eq!(r["type"], "settings", "{r}");
    // Whole states the subscriber held before convergence: (updates seen, light in it).
    let mut states: Vec<(u64, f64)> = Vec::new();
    viewer
        .pump_until(|m| {
            if m.at.is_some()
                && m.estimate["converged"] == json!(false)
                && states.last().is_none_or(|s| s.0 != m.updates)
            {
                states.push((m.updates, total(m)));
            }
            m.converged()
        })
        .await;
    let done = total(&viewer.mirror);
    let partial: Vec<_> = states.iter().filter(|s| s.1 > 0.0 && s.1 < done).collect();
    println!(
        "{} whole states before convergence, {} lit",
        states.len(),
        partial.len()
    );
    assert!(
        partial.len() >= 2,
        "whole states before convergence: {states:?} (converged total {done})"
    );
    let (_, served) = server_page(server.addr, 0).await;
    assert_eq!(viewer.mirror.pages[0].2, served, "rebuilt = served");
    viewer.close().await;
    editor.close().await;
    server.stop().await;
}

/// The `scene` message reports each object's transform exactly as the server holds it: a
/// DCC client echoing every reported transform back as `move_object` (a sync) changes no
/// bit of the converged lightmap. Reporting the matrix decomposed used to come back with
/// scale 0.99999994 for a rotated box and change thousands of lightmap values.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn echoing_the_reported_transforms_changes_nothing() {
    use kiln::scene::Transform;
    // A placement whose matrix does not decompose back to it exactly.
    let placement = (1..400)
        .map(|k| {
            let axis = glam::Vec3::new(1.0, 2.0, 3.0).normalize();
            Transform {
                translation: [0.1, 0.3, 0.2],
                rotation: glam::Quat::from_axis_angle(axis, 0.0123 * k as f32).to_array(),
                scale: [0.9, 1.1, 0.7],
            }
        })
        .find(|t| Transform::from_affine(&t.to_affine()) != *t)
        .expect("an inexact decomposition");
    let server = start(options()).await.unwrap();
    let addr = server.addr;
    let mut editor = Client::connect(addr).await;
    editor.hello("editor", Some(&server.token)).await;
    let ack = editor
        .request(
            json!({"type": "edit", "id": "m", "edit": {"edit": "move_object",
            "object": 6, "transform": placement}}),
        )
        .await;
    assert_eq!(ack["type"], "ack", "{ack}");
    wait_converged(addr).await;
    let (_, before) = server_page(addr, 0).await;
    let reported = editor.request(json!({"type": "scene", "id": "s"})).await;
    let objects = reported["objects"].as_array().unwrap().clone();
    let as_held: Transform = serde_json::from_value(objects[6]["transform"].clone()).unwrap();
    assert_eq!(as_held, placement, "reported as given");
    for (i, o) in objects.iter().enumerate() {
        let ack = editor
            .request(
                json!({"type": "edit", "id": i, "edit": {"edit": "move_object",
                "object": o["id"], "transform": o["transform"]}}),
            )
            .await;
        assert_eq!(ack["type"], "ack", "{ack}");
    }
    let h = wait_converged(addr).await;
    assert_eq!(h["epoch"], 1 + objects.len() as u64, "every echo applied");
    let (_, after) = server_page(addr, 0).await;
    let changed = bits(&before)
        .iter()
        .zip(bits(&after))
        .filter(|(a, b)| **a != *b)
        .count();
    assert_eq!(changed, 0, "{changed} lightmap values changed");
    server.stop().await;
}

/// Objects imported from a GLB (Blender's, whose nodes rotate the boxes) report a placement
/// that moves them back to the same matrix, and the same placement after a GLB round trip
/// through kiln's export.
#[test]
fn imported_placements_round_trip() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/cornell_point.glb");
    let scene = kiln::scene::gltf_import::load_path(&path).unwrap().scene;
    let state = scene.current();
    for o in state.objects.values() {
        assert_eq!(o.placement.to_affine(), o.transform, "{}", o.name);
    }
    let glb = kiln::scene::gltf_export::to_glb(state).unwrap();
    let again = kiln::scene::gltf_import::load_slice(&glb, None)
        .unwrap()
        .scene;
    for (a, b) in state.objects.values().zip(again.current().objects.values()) {
        assert_eq!(a.placement, b.placement, "{}", a.name);
        assert_eq!(a.transform, b.transform, "{}", a.name);
    }
}

/// A web app on another origin can read every HTTP endpoint (CORS): the downloads and the
/// health carry `Access-Control-Allow-Origin: *` with `X-Kiln-Seq` exposed, and a preflight
/// for `POST /probe` is answered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn other_origins_may_read_the_http_endpoints() {
    let server = start(options()).await.unwrap();
    let addr = server.addr;
    wait_converged(addr).await;
    for path in [
        "/scene.glb",
        "/lightmap/0.exr",
        "/healthz",
        "/metrics",
        "/no/such",
    ] {
        let (status, headers, _) = http_get(addr, path).await;
        assert!(status == 200 || path == "/no/such", "{path}: {status}");
        assert_eq!(
            header(&headers, "access-control-allow-origin"),
            Some("*"),
            "{path}"
        );
        assert_eq!(
            header(&headers, "access-control-expose-headers"),
            Some("x-kiln-seq"),
            "{path}"
        );
    }
    let (status, headers, _) = http_request(addr, "OPTIONS", "/probe", b"").await;
    assert_eq!(status, 204);
    assert!(header(&headers, "access-control-allow-methods").is_some_and(|m| m.contains("POST")));
    assert_eq!(
        header(&headers, "access-control-allow-headers"),
        Some("content-type")
    );
    let body = br#"{"points":[{"position":[0,0,0],"normal":[0,1,0]}]}"#;
    let (status, headers, _) = http_request(addr, "POST", "/probe", body).await;
    assert_eq!(status, 200);
    assert_eq!(header(&headers, "access-control-allow-origin"), Some("*"));
    server.stop().await;
}

/// `--cors-origin` names the only origins whose web apps may read: theirs is echoed (with
/// `Vary: Origin`), any other gets no CORS header, and malformed origins are refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cors_origins_can_be_limited() {
    use kiln::server::http::CorsOrigins;
    let mut o = options();
    o.cors = CorsOrigins::parse(&["https://viewer.example".into()]).unwrap();
    let server = start(o).await.unwrap();
    let addr = server.addr;
    for (origin, allowed) in [
        (Some("https://viewer.example"), true),
        (Some("https://elsewhere.example"), false),
        (None, false),
    ] {
        let headers: Vec<(&str, &str)> = origin.iter().map(|o| ("Origin", *o)).collect();
        for method in ["GET", "OPTIONS"] {
            let (_, h, _) = http_request_with(addr, method, "/healthz", &headers, b"").await;
            assert_eq!(
                header(&h, "access-control-allow-origin"),
                origin.filter(|_| allowed),
                "{method} from {origin:?}"
            );
            assert_eq!(header(&h, "vary"), Some("origin"));
        }
    }
    server.stop().await;
    assert_eq!(CorsOrigins::parse(&[]), Ok(CorsOrigins::Any));
    assert_eq!(CorsOrigins::parse(&["*".into()]), Ok(CorsOrigins::Any));
    assert_eq!(
        CorsOrigins::parse(&["none".into()]),
        Ok(CorsOrigins::Only(vec![]))
    );
    for bad in ["viewer.example", "https://viewer.example/app", "https://"] {
        let e = CorsOrigins::parse(&[bad.into()]).unwrap_err();
        assert!(e.contains(bad), "{e}");
    }
}

/// Over the websocket, as a DCC tool thinks: edits name objects and lights, and a name the
/// scene does not have is an `unknown_id` error naming the field; the connection stays.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn editors_address_objects_and_lights_by_name() {
    let server = start(options()).await.unwrap();
    let addr = server.addr;
    let mut editor = Client::connect(addr).await;
    editor.hello("editor", Some(&server.token)).await;
    let edit = |id: u32, edit: serde_json::Value| json!({"type": "edit", "id": id, "edit": edit});
    let ack = editor
        .request(edit(
            1,
            json!({"edit": "move_object", "object": "short_box",
            "transform": {"translation": [0.2, 0.3, 0.1]}}),
        ))
        .await;
    assert_eq!(ack["type"], "ack", "{ack}");
    let ack = editor
        .request(edit(
            2,
            json!({"edit": "modify_light", "light": "ceiling_light",
            "change": {"color": [1.0, 0.9, 0.8]}}),
        ))
        .await;
    assert_eq!(ack["type"], "ack", "{ack}");
    let err = editor
        .request(edit(
            3,
            json!({"edit": "remove_object", "object": "no_such_box"}),
        ))
        .await;
    assert_eq!(err["type"], "error", "{err}");
    assert_eq!(err["code"], "unknown_id", "{err}");
    assert_eq!(err["field"], "edit.object", "{err}");
    // The scene as the engine holds it once both edits are applied.
    wait_converged(addr).await;
    let scene = editor.request(json!({"type": "scene", "id": "s"})).await;
    assert_eq!(
        scene["objects"][6]["transform"]["translation"],
        json!([0.2, 0.3, 0.1])
    );
    assert_eq!(scene["epoch"], 2);
    server.stop().await;
}

/// Objects added through the websocket get lightmap texels (issue 16): a large one that
/// fits on no page makes a new page, announced with `pages` before its frames; a subscriber
/// to every page rebuilds it, and every page, the new one included, equals the server's EXR
/// bit for bit once converged.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn added_objects_are_lit_on_new_pages_subscribers_are_told_of() {
    let mut s = settings();
    s.atlas.texels_per_metre = 16.0;
    let server = start(ServeOptions::new(demo::cornell(), "demo:cornell", s))
        .await
        .unwrap();
    let addr = server.addr;
    let mut editor = Client::connect(addr).await;
    editor.hello("editor", Some(&server.token)).await;
    let mut viewer = Client::connect(addr).await;
    let welcome = viewer.hello("viewer", None).await;
    let pages = welcome["pages"].as_array().unwrap().len();
    viewer
        .subscribe(json!({"type": "subscribe", "id": 1, "encoding": "f32"}))
        .await;
    wait_converged(addr).await;
    // The short box's mesh as a plate on the floor, wider than any gap the page has, and a
    // small box.
    for (name, scale, height) in [("plate", [2.8, 0.05, 2.8], 0.02), ("small", [0.2; 3], 0.8)] {
        let ack = editor
            .request(
                json!({"type": "edit", "id": name, "edit": {"edit": "add_object",
                "name": name, "mesh": "short_box", "materials": ["white"],
                "transform": {"translation": [0.0, height, 0.0], "scale": scale}}}),
            )
            .await;
        assert_eq!(ack["type"], "ack", "{ack}");
    }
    let seq = wait_converged(addr).await["seq"].as_u64().unwrap();
    viewer
        .pump_until(|m| m.at == Some(seq) && m.converged())
        .await;
    assert!(viewer.seen.iter().any(|m| m["type"] == "pages"));
    for m in &viewer.seen {
        assert_valid(server_schema(), m);
    }
    assert!(
        viewer.mirror.pages.len() > pages,
        "no page was added: {} pages",
        viewer.mirror.pages.len()
    );
    let scene = editor.request(json!({"type": "scene", "id": "s"})).await;
    assert_valid(server_schema(), &scene);
    for (p, (_, _, texels)) in viewer.mirror.pages.iter().enumerate() {
        let (_, exr) = server_page(addr, p).await;
        assert_eq!(bits(texels), bits(&exr), "page {p}");
    }
    let new_page = &viewer.mirror.pages[pages].2;
    assert!(
        new_page.iter().any(|t| t[1] > 0.0),
        "the new page holds no light"
    );
    // Where each object's triangles lie in the atlas: the plate on the new page, every UV
    // inside its page, three corners per triangle.
    let (status, headers, body) = http_get(addr, "/lightmap/uvs.json").await;
    assert_eq!(status, 200);
    assert!(header(&headers, "x-kiln-seq").is_some());
    let uvs: Value = serde_json::from_slice(&body).unwrap();
    let sizes = uvs["pages"].as_array().unwrap();
    assert_eq!(sizes.len(), viewer.mirror.pages.len());
    let objects = uvs["objects"].as_array().unwrap();
    assert_eq!(objects.len(), 7 + 2, "every lightmapped object");
    for o in objects {
        let tris = o["pages"].as_array().unwrap();
        assert_eq!(o["positions"].as_array().unwrap().len(), 9 * tris.len());
        let flat = o["uvs"].as_array().unwrap();
        assert_eq!(flat.len(), 6 * tris.len());
        for (t, page) in tris.iter().enumerate() {
            let p = &sizes[page.as_u64().unwrap() as usize];
            for c in 0..3 {
                let x = flat[6 * t + 2 * c].as_f64().unwrap();
                let y = flat[6 * t + 2 * c + 1].as_f64().unwrap();
                assert!(
                    (0.0..=p["width"].as_f64().unwrap()).contains(&x),
                    "{}",
                    o["name"]
                );
                assert!(
                    (0.0..=p["height"].as_f64().unwrap()).contains(&y),
                    "{}",
                    o["name"]
                );
            }
        }
    }
    let plate = objects.iter().find(|o| o["name"] == "plate").unwrap();
    let on_new = plate["pages"].as_array().unwrap();
    assert!(on_new.iter().any(|p| p.as_u64() == Some(pages as u64)));
    for c in [editor, viewer] {
        c.close().await;
    }
    server.stop().await;
}

/// With `batch_bytes`, frames come packed several to a binary message, none cut and none
/// passing the size (unless alone), and rebuild the served lightmap bit for bit as single
/// frames do; a size past the limit is refused with the field named.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batched_frames_rebuild_the_lightmap_bit_for_bit() {
    let mut s = settings();
    s.atlas.texels_per_metre = 24.0;
    let server = start(ServeOptions::new(demo::cornell(), "demo:cornell", s))
        .await
        .unwrap();
    let addr = server.addr;
    let mut viewer = Client::connect(addr).await;
    viewer.hello("viewer", None).await;
    let refused = viewer
        .request(json!({"type": "subscribe", "id": "big", "encoding": "f32", "batch_bytes": (16 << 20) + 1}))
        .await;
    assert_eq!(refused["code"], "bad_field", "{refused}");
    assert_eq!(refused["field"], "batch_bytes", "{refused}");
    const BATCH: u64 = 200_000;
    viewer
        .subscribe(json!({"type": "subscribe", "id": 1, "encoding": "f32", "batch_bytes": BATCH}))
        .await;
    let seq = wait_converged(addr).await["seq"].as_u64().unwrap();
    viewer
        .pump_until(|m| m.at == Some(seq) && m.converged())
        .await;
    let m = &viewer.mirror;
    assert_eq!(m.gaps, 0);
    assert!(
        m.frames >= 2 * m.messages,
        "{} frames in {} messages",
        m.frames,
        m.messages
    );
    // A 64² f32 tile is 49,192 bytes: four to a message of 200,000.
    assert!(
        m.frame_bytes <= m.messages * BATCH,
        "{} bytes in {} messages",
        m.frame_bytes,
        m.messages
    );
    for (p, (_, _, texels)) in m.pages.iter().enumerate() {
        let (_, exr) = server_page(addr, p).await;
        assert_eq!(bits(texels), bits(&exr), "page {p}");
    }
    server.stop().await;
}
