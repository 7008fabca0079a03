//! The web viewer in a real headless Chromium (WebGL on SwiftShader), driven as a user would
//! with mouse and keys over the DevTools protocol, checked on screenshots: the 3D view of the
//! Cornell box shows light and shadow where the server says they are, a gizmo drag moves a
//! box and its shadow, undo puts it back, a light's intensity changes from its field, false
//! colour shows its legend, and a click reads the illuminance the server's probe gives at
//! that point; a Blender file's base-colour texture shows; and the page takes a 2045² page
//! changing 20 times a second without a resync.

mod browser;
mod server_support;

use browser::{pixel_luminance, Browser};
use kiln::scene::demo;
use kiln::server::{start, ServeOptions};
use serde_json::{json, Value};
use server_support::*;
use std::time::Duration;

// Null until the page's module has run.
const STATUS: &str = "window.kiln ? kiln.status() : null";

/// Lux (luminance-weighted) that `POST /probe` reads from the lights at a floor point.
async fn floor_lux(addr: std::net::SocketAddr, p: [f64; 3]) -> f64 {
    let body = json!({"points": [{"position": p, "normal": [0, 1, 0]}], "source": "lights"});
    let (status, _, body) = http_request(addr, "POST", "/probe", body.to_string().as_bytes()).await;
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    let v: Value = serde_json::from_slice(&body).unwrap();
    let c = &v["lux"][0];
    0.2126 * c[0].as_f64().unwrap()
        + 0.7152 * c[1].as_f64().unwrap()
        + 0.0722 * c[2].as_f64().unwrap()
}

async fn screen_point(b: &mut Browser, p: [f64; 3]) -> (f64, f64) {
    let v = b
        .eval(&format!("kiln.project([{}, {}, {}])", p[0], p[1], p[2]))
        .await;
    (v[0].as_f64().unwrap(), v[1].as_f64().unwrap())
}

/// The server's health once it has applied and converged every edit it accepted.
async fn applied(addr: std::net::SocketAddr) -> Value {
    loop {
        let h = wait_converged(addr).await;
        if h["epoch"] == h["accepted_epoch"] {
            return h;
        }
    }
}

/// Waits until the page holds a converged state of `epoch` and has drawn it.
async fn settled(b: &mut Browser, epoch: u64) -> Value {
    let v = b
        .wait_for(&format!("epoch {epoch}, converged"), STATUS, |v| {
            v["converged"] == "yes" && v["epoch"] == epoch && v["glbLoads"].as_u64() >= Some(1)
        })
        .await;
    // The state's textures reach the screen with the next frame.
    tokio::time::sleep(Duration::from_millis(400)).await;
    v
}

async fn short_box_x(addr: std::net::SocketAddr) -> f64 {
    let mut c = Client::connect(addr).await;
    c.hello("viewer", None).await;
    let scene = c.request(json!({"type": "scene", "id": "s"})).await;
    let o = scene["objects"]
        .as_array()
        .unwrap()
        .iter()
        .find(|o| o["name"] == "short_box")
        .unwrap()
        .clone();
    o["transform"]["translation"][0].as_f64().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_3d_view_shows_light_and_shadow_edits_through_a_gizmo_and_reads_lux() {
    let Some(mut b) = Browser::launch("viewer-3d").await else {
        return;
    };
    let mut s = settings();
    s.atlas.texels_per_metre = 10.0;
    let server = start(ServeOptions::new(demo::cornell(), "demo:cornell", s))
        .await
        .unwrap();
    let addr = server.addr;
    // Two floor points in front of the boxes: one in the open, one in the short box's shadow.
    let (open, shadowed) = ([-0.5, 0.0, 0.7], [0.7, 0.0, 0.9]);
    let (open_lux, shadow_lux) = (floor_lux(addr, open).await, floor_lux(addr, shadowed).await);
    assert!(
        open_lux > 3.0 * shadow_lux,
        "the scene itself: {open_lux} lx in the open, {shadow_lux} lx in the shadow"
    );

    b.navigate(&format!("http://{addr}/?token={}", server.token))
        .await;
    let v = settled(&mut b, 0).await;
    assert_eq!(v["role"], "editor", "{v}");
    assert!(v["surfaces"].as_u64() >= Some(7), "{v}");
    let shot = b.screenshot().await;
    let (po, ps) = (
        screen_point(&mut b, open).await,
        screen_point(&mut b, shadowed).await,
    );
    let (lo, ls) = (
        pixel_luminance(&shot, po.0, po.1, 2),
        pixel_luminance(&shot, ps.0, ps.1, 2),
    );
    assert!(
        lo > 2.0 * ls && ls > 0.0,
        "on screen, the open floor ({lo}) is brighter than the shadowed floor ({ls})"
    );

    // Click the short box's front face: it is selected.
    let front = screen_point(&mut b, [0.4, 0.3, 0.66]).await;
    b.click(front.0, front.1).await;
    let v = b
        .wait_for("the short box selected", STATUS, |v| {
            v["selection"]["kind"] == "object"
        })
        .await;
    assert_eq!(v["selection"]["id"], 6, "{v}");
    tokio::time::sleep(Duration::from_millis(300)).await;
    // Drag the gizmo's X handle by what half a metre to the left is on screen.
    let handle = b.eval("kiln.gizmoHandle('X')").await;
    let handle = (handle[0].as_f64().unwrap(), handle[1].as_f64().unwrap());
    let (from, to) = (
        screen_point(&mut b, [0.4, 0.3, 0.35]).await,
        screen_point(&mut b, [-0.1, 0.3, 0.35]).await,
    );
    let dragging = std::time::Instant::now();
    b.drag(
        handle,
        (handle.0 + to.0 - from.0, handle.1 + to.1 - from.1),
        12,
    )
    .await;
    let drag_ms = dragging.elapsed().as_millis() as u64;
    // The drag's edits were coalesced: at most one per 100 ms and the final one, not one
    // per pointer move.
    b.wait_for("the drag's edits acknowledged", STATUS, |v| {
        v["epoch"].as_u64() >= Some(1) && v["editsInFlight"] == 0
    })
    .await;
    // Once the server has applied the last of them (the scene reports applied edits):
    let epoch = applied(addr).await["epoch"].as_u64().unwrap();
    let x = short_box_x(addr).await;
    assert!((x - -0.1).abs() < 0.1, "the box moved to x = {x}");
    assert!(
        epoch <= 2 + drag_ms / 100,
        "the drag sent {epoch} edits for 12 pointer moves in {drag_ms} ms"
    );
    settled(&mut b, epoch).await;
    let ps = screen_point(&mut b, shadowed).await;
    let shot = b.screenshot().await;
    let ls_after = pixel_luminance(&shot, ps.0, ps.1, 2);
    let lit_now = floor_lux(addr, shadowed).await;
    assert!(
        lit_now > 3.0 * shadow_lux,
        "the server lights the old shadow: {lit_now} lx"
    );
    assert!(
        ls_after > 2.0 * ls,
        "the shadow moved: the floor there went from {ls} to {ls_after} on screen"
    );

    // Undo puts the box back exactly where it was.
    b.eval("document.getElementById('undo').click()").await;
    b.wait_for("the undo acknowledged", STATUS, |v| {
        v["epoch"].as_u64() > Some(epoch)
    })
    .await;
    let x = short_box_x(addr).await;
    assert!((x - 0.4).abs() < 1e-5, "undo put the box at x = {x}");
    b.key("Escape").await;

    // A light's intensity from the page: pick the light, type a new value; undo restores it.
    let lumens = || async {
        let h = applied(addr).await;
        let mut c = Client::connect(addr).await;
        c.hello("viewer", None).await;
        let scene = c.request(json!({"type": "scene", "id": "s"})).await;
        (
            h["epoch"].as_u64().unwrap(),
            scene["lights"][0]["light"]["intensity"]["lumens"]
                .as_f64()
                .unwrap(),
        )
    };
    let (_, before) = lumens().await;
    b.eval("(() => { const p = document.getElementById('light-pick'); p.value = '0'; p.dispatchEvent(new Event('change')); })()")
        .await;
    b.wait_for("the light selected", STATUS, |v| {
        v["selection"]["kind"] == "light"
    })
    .await;
    b.eval("(() => { const i = document.getElementById('light-intensity'); i.focus(); i.select(); })()")
        .await;
    b.call("Input.insertText", json!({"text": "1500"})).await;
    b.eval("document.getElementById('light-intensity').blur()")
        .await;
    b.wait_for("the intensity edit sent", STATUS, |v| {
        v["editsInFlight"] == 0 && v["undo"] == true
    })
    .await;
    let (epoch, dimmed) = lumens().await;
    assert_eq!((before, dimmed), (3000.0, 1500.0));
    b.eval("document.getElementById('undo').click()").await;
    b.wait_for("the undo acknowledged", STATUS, |v| {
        v["epoch"].as_u64() > Some(epoch) && v["editsInFlight"] == 0
    })
    .await;
    assert_eq!(lumens().await.1, 3000.0, "undo restores the lumens");
    b.key("Escape").await;

    // False colour: the legend shows, with its ramp and lux labels.
    b.eval("(() => { const m = document.getElementById('mode'); m.value = 'lux'; m.dispatchEvent(new Event('change')); })()")
        .await;
    let h = wait_converged(addr).await;
    let v = settled(&mut b, h["epoch"].as_u64().unwrap()).await;
    assert_eq!(v["legend"], true, "{v}");
    let ticks: Vec<&str> = v["legendTicks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap())
        .collect();
    assert!(
        ticks.len() >= 3 && ticks.iter().all(|t| t.ends_with("lx")),
        "{ticks:?}"
    );
    let ramp = b
        .eval("(() => { const r = document.getElementById('legend-ramp').getBoundingClientRect(); return [r.left + r.width / 2, r.top + 3, r.bottom - 3]; })()")
        .await;
    let (po, ps) = (
        screen_point(&mut b, open).await,
        screen_point(&mut b, shadowed).await,
    );
    let shot = b.screenshot().await;
    let (rx, top, bottom) = (
        ramp[0].as_f64().unwrap() as u32,
        ramp[1].as_f64().unwrap() as u32,
        ramp[2].as_f64().unwrap() as u32,
    );
    let (bright, dim) = (shot.get_pixel(rx, top), shot.get_pixel(rx, bottom));
    assert!(
        bright[0] as i32 - bright[2] as i32 > -60 && dim[2] as i32 > dim[0] as i32 + 40,
        "the legend's ramp runs from blue (dim) to warm (bright): {dim:?} .. {bright:?}"
    );
    // In false colour the open floor and the shadow get different colours.
    let (a, c) = (
        shot.get_pixel(po.0 as u32, po.1 as u32),
        shot.get_pixel(ps.0 as u32, ps.1 as u32),
    );
    let distance: i32 = (0..3).map(|k| (a[k] as i32 - c[k] as i32).abs()).sum();
    assert!(distance > 80, "false colours {a:?} and {c:?} differ");

    // A click on the open floor reads its lux: within 1% of POST /probe there.
    let before = b.eval_json(STATUS).await["probes"].as_u64().unwrap();
    b.click(po.0, po.1).await;
    let v = b
        .wait_for("a new lux reading", STATUS, |v| {
            v["probes"].as_u64() > Some(before)
        })
        .await;
    let at: Vec<f64> = v["probe"]["position"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_f64().unwrap())
        .collect();
    let off = ((at[0] - open[0]).powi(2) + at[1].powi(2) + (at[2] - open[2]).powi(2)).sqrt();
    assert!(
        off < 0.02,
        "the click hit {at:?}, {off} m from the point aimed at"
    );
    let shown = v["probe"]["illuminance"].as_f64().unwrap();
    let probe = floor_lux(addr, open).await;
    assert!(
        (shown - probe).abs() <= 0.01 * probe,
        "the page shows {shown} lx, POST /probe reads {probe} lx"
    );
    assert!(
        v["readout"].as_str().unwrap().contains("lx"),
        "{}",
        v["readout"]
    );
    assert_eq!(v["resyncs"], 0, "{v}");

    // An object another editor adds: the page reads the scene again and draws it.
    let mut editor = Client::connect(addr).await;
    editor.hello("editor", Some(&server.token)).await;
    let ack = editor
        .request(
            json!({"type": "edit", "id": "add", "edit": {"edit": "add_object",
            "name": "cube", "mesh": "short_box", "materials": ["white"],
            "transform": {"translation": [-0.5, 1.5, 0.5], "scale": [0.3, 0.3, 0.3]}}}),
        )
        .await;
    assert_eq!(ack["type"], "ack", "{ack}");
    let (loads, surfaces) = (v["glbLoads"].as_u64(), v["surfaces"].as_u64());
    let v = b
        .wait_for("the added object drawn", STATUS, |s| {
            s["glbLoads"].as_u64() > loads && s["surfaces"].as_u64() > surfaces
        })
        .await;
    assert_eq!(v["resyncs"], 0, "{v}");
    assert!(b.errors.is_empty(), "page errors: {:?}", b.errors);
    server.stop().await;
}

/// Lux of texel (x, y) in publication pattern `k` (0 or 1): every texel changes between the
/// two, across three decades.
fn pattern(k: usize, x: u32, y: u32) -> [f32; 3] {
    let base = 10f32.powf(1.0 + 3.0 * ((x + 2 * y) % 997) as f32 / 997.0);
    let f = if k == 0 { 1.0 } else { 1.5 };
    [base * f, base * f * 0.8, base * f * 0.6]
}

/// The browser's side of a busy stream: a 2048² page changing every texel 20 times a second.
/// The engine on these CPU-only machines cannot produce that, so the test publishes the
/// states itself, through the server's published state: the server's subscription, framing
/// and websocket are the real ones, and so is everything the page does.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_viewer_keeps_up_with_20_publications_a_second_of_a_2048_page() {
    use kiln::scene::{Aperture, EmissionProfile, Intensity, Light, Material};
    use kiln::server::published::PublishedTile;
    use std::sync::Arc;
    const PUBLICATIONS: usize = 100;
    let Some(mut b) = Browser::launch("viewer-rate").await else {
        return;
    };
    let mut builder = demo::SceneBuilder::default();
    let grey = builder.material(Material::diffuse("grey", glam::Vec3::splat(0.5)));
    builder.floor(20.0, grey);
    builder.light(Light {
        range: None,
        name: "lamp".into(),
        position: glam::Vec3::new(0.0, 3.0, 0.0),
        rotation: glam::Quat::IDENTITY,
        aperture: Aperture::Point,
        profile: EmissionProfile::Isotropic,
        intensity: Intensity::Lumens(1000.0),
        color: glam::Vec3::ONE,
    });
    let mut s = settings();
    s.atlas.page_size = 2048;
    s.atlas.texels_per_metre = 102.0;
    s.atlas.validity_rays = 0;
    let mut options = ServeOptions::new(builder.finish(), "test:floor", s);
    options.pacing.paused = true;
    let server = start(options).await.unwrap();
    let shared = server.app.shared.clone();
    let (w, h, tiles_x, tiles_y) = {
        let p = shared.published.read().unwrap();
        assert_eq!(p.pages.len(), 1);
        let pg = &p.pages[0];
        (pg.width, pg.height, pg.tiles_x, pg.tiles_y)
    };
    assert!(w >= 2000 && h >= 2000, "a page of {w}×{h}");
    // Both patterns' tiles, made once (as the engine's unchanged tiles are kept).
    let patterns: Vec<Vec<Arc<PublishedTile>>> = (0..2)
        .map(|k| {
            let p = shared.published.read().unwrap();
            let pg = &p.pages[0];
            (0..tiles_y)
                .flat_map(|ty| (0..tiles_x).map(move |tx| (tx, ty)))
                .map(|(tx, ty)| {
                    let (x0, y0, tw, th) = pg.tile_rect(tx, ty);
                    let texels = (0..th)
                        .flat_map(|y| (0..tw).map(move |x| pattern(k, x0 + x, y0 + y)))
                        .collect();
                    Arc::new(PublishedTile::new(texels))
                })
                .collect()
        })
        .collect();

    b.navigate(&format!("http://{}/", server.addr)).await;
    let first = b
        .wait_for("the page's first state", STATUS, |v| {
            v["states"].as_u64() >= Some(1) && v["glbLoads"].as_u64() >= Some(1)
        })
        .await;
    let first_seq = first["seq"].as_u64().unwrap();
    let started = std::time::Instant::now();
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    let mut last = 0;
    for k in 0..PUBLICATIONS {
        tick.tick().await;
        let mut p = shared.published.write().unwrap();
        let next = p.seq + 1;
        let pg = &mut p.pages[0];
        for (i, t) in patterns[k % 2].iter().enumerate() {
            pg.tiles[i] = t.clone();
            pg.tile_seq[i] = next;
        }
        p.seq = next;
        drop(p);
        shared.seq.send_replace(next);
        last = next;
    }
    let offered = started.elapsed().as_secs_f64();
    let v = b
        .wait_for("the last publication", STATUS, |v| {
            v["seq"].as_u64() == Some(last)
        })
        .await;
    let took = started.elapsed().as_secs_f64();
    let states = v["states"].as_u64().unwrap() - first["states"].as_u64().unwrap();
    let skipped = v["skipped"].as_u64().unwrap();
    let ms: Vec<f64> = v["uploadMs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let mean = ms.iter().sum::<f64>() / ms.len() as f64;
    let max = ms.iter().cloned().fold(0.0, f64::max);
    println!(
        "viewer rate: {PUBLICATIONS} publications of a {w}×{h} page (every tile) offered in \
         {offered:.2} s ({:.1}/s); the page applied {states} states ({skipped} folded by the \
         server into later deltas) by {took:.2} s; script time per state mean {mean:.1} ms, \
         max {max:.1} ms",
        PUBLICATIONS as f64 / offered
    );
    println!(
        "message handling {:.0} ms in all over the run",
        v["scriptMs"].as_f64().unwrap() - first["scriptMs"].as_f64().unwrap()
    );
    assert_eq!(v["resyncs"], 0, "{v}");
    assert_eq!(
        states + skipped,
        last - first_seq,
        "every publication was applied or folded into a delta: {v}"
    );
    // The page holds the last publication's texels (within RGBE precision).
    let k = (PUBLICATIONS - 1) % 2;
    for (x, y) in [(0, 0), (w / 2, h / 3), (w - 1, h - 1), (1234 % w, 1500 % h)] {
        let got = b.eval(&format!("kiln.texel(0, {x}, {y})")).await;
        let want = pattern(k, x, y);
        for c in 0..3 {
            let g = got[c].as_f64().unwrap() as f32;
            assert!(
                (g - want[c]).abs() <= 0.01 * want[0],
                "texel ({x}, {y}) channel {c}: {g}, published {}",
                want[c]
            );
        }
    }
    assert!(b.errors.is_empty(), "page errors: {:?}", b.errors);
    server.stop().await;
}

/// A Blender file's base-colour texture shows on its surfaces: across a checker floor lit
/// by one lamp, neighbouring squares alternate bright and dark on screen (the lightmap
/// itself is smooth there), so the page draws albedo × texture × E / π, not the mean.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_3d_view_shows_the_assets_base_colour_texture() {
    let Some(mut b) = Browser::launch("viewer-texture").await else {
        return;
    };
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/textured_floor.glb");
    let scene = kiln::scene::gltf_import::load_path(&path).unwrap().scene;
    let mut s = settings();
    s.atlas.texels_per_metre = 8.0;
    let server = start(ServeOptions::new(scene, "textured_floor.glb", s))
        .await
        .unwrap();
    b.navigate(&format!(
        "http://{}/?camera=0,4,5&target=0,0,0",
        server.addr
    ))
    .await;
    settled(&mut b, 0).await;
    // Square centres along a row in front of the cube (the checker's squares are 0.5 m).
    let xs = [-1.25, -0.75, -0.25, 0.25, 0.75, 1.25];
    let mut points = Vec::new();
    for x in xs {
        points.push(screen_point(&mut b, [x, 0.0, 0.75]).await);
    }
    let shot = b.screenshot().await;
    let l: Vec<f64> = points
        .iter()
        .map(|p| pixel_luminance(&shot, p.0, p.1, 2))
        .collect();
    for i in 1..l.len() {
        let (hi, lo) = (l[i].max(l[i - 1]), l[i].min(l[i - 1]));
        assert!(hi > 2.0 * lo, "squares {} and {i} on screen: {l:?}", i - 1);
        if i >= 2 {
            assert_eq!(
                l[i] > l[i - 1],
                l[i - 2] > l[i - 1],
                "bright and dark alternate: {l:?}"
            );
        }
    }
    assert!(b.errors.is_empty(), "page errors: {:?}", b.errors);
    server.stop().await;
}
