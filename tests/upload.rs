//! Scene upload (`PUT /scene`, issue 16) through the real binary: an editor's GLB replaces
//! the served scene; the converged lightmap equals `kiln bake` of that GLB bit for bit; a
//! subscriber is told the new pages and rebuilds them; bad uploads change nothing; the
//! journal starts over from the upload, so a restarted server and `kiln replay` restore it
//! with the edits made after it.

mod server_support;

use serde_json::{json, Value};
use server_support::*;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const TOKEN: &str = "upload-test-token-0123456789";

/// Small settings, as flags, the server and the bake share.
const SMALL: [&str; 8] = [
    "--paths",
    "3000",
    "--budget",
    "48",
    "--texel-density",
    "5",
    "--device",
    "cpu",
];

fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("kiln-upload-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// A served child process, killed when dropped (a failing test leaves no server behind).
struct Served(std::process::Child);

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn serve(dir: &Path, scene: &[&str]) -> (Served, std::net::SocketAddr) {
    let token_file = dir.join("token");
    std::fs::write(&token_file, TOKEN).unwrap();
    let journal = dir.join("journal");
    let mut args: Vec<&OsStr> = SMALL.iter().map(OsStr::new).collect();
    args.extend([
        OsStr::new("--journal"),
        journal.as_os_str(),
        OsStr::new("--token-file"),
        token_file.as_os_str(),
    ]);
    args.extend(scene.iter().map(OsStr::new));
    let (child, addr) = spawn_serve(&args, Stdio::inherit());
    (Served(child), addr)
}

async fn put_scene(
    addr: std::net::SocketAddr,
    query: &str,
    token: Option<&str>,
    body: &[u8],
) -> (u16, Value) {
    let auth = token.map(|t| format!("Bearer {t}"));
    let headers: Vec<(&str, &str)> = auth
        .as_deref()
        .map(|a| vec![("Authorization", a)])
        .unwrap_or_default();
    let (status, _, body) =
        http_request_with(addr, "PUT", &format!("/scene{query}"), &headers, body).await;
    (status, serde_json::from_slice(&body).unwrap())
}

async fn object_names(editor: &mut Client) -> Vec<String> {
    let scene = editor.request(json!({"type": "scene", "id": "s"})).await;
    scene["objects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o["name"].as_str().unwrap().to_string())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_uploaded_scene_is_served_baked_exactly_and_restored_from_the_journal() {
    let dir = out_dir("serve");
    let (child, addr) = serve(&dir, &["--demo", "cornell"]);
    let mut editor = Client::connect(addr).await;
    assert_eq!(editor.hello("editor", Some(TOKEN)).await["type"], "welcome");
    let cornell = object_names(&mut editor).await;
    let mut viewer = Client::connect(addr).await;
    viewer.hello("viewer", None).await;
    viewer
        .subscribe(json!({"type": "subscribe", "id": 1, "encoding": "f32"}))
        .await;

    // Refused: no token, a wrong one, not a GLB, a GLB that does not load, a bad name.
    let glb = std::fs::read(data("room_spots.glb")).unwrap();
    let (status, e) = put_scene(addr, "", None, &glb).await;
    assert_eq!(
        (status, e["code"].as_str()),
        (401, Some("unauthorized")),
        "{e}"
    );
    let (status, _) = put_scene(addr, "", Some("not-the-token-at-all"), &glb).await;
    assert_eq!(status, 401);
    let (status, e) = put_scene(addr, "", Some(TOKEN), b"{\"asset\": {}}").await;
    assert_eq!(
        (status, e["code"].as_str()),
        (400, Some("bad_scene")),
        "{e}"
    );
    let (status, e) = put_scene(
        addr,
        "",
        Some(TOKEN),
        &[b"glTF".as_slice(), &[0; 20]].concat(),
    )
    .await;
    assert_eq!(
        (status, e["code"].as_str()),
        (400, Some("bad_scene")),
        "{e}"
    );
    let mut broken = glb.clone();
    broken.truncate(glb.len() / 2);
    let (status, e) = put_scene(addr, "", Some(TOKEN), &broken).await;
    assert_eq!(
        (status, e["code"].as_str()),
        (400, Some("bad_scene")),
        "{e}"
    );
    assert!(
        e["message"].as_str().unwrap().contains("does not load"),
        "{e}"
    );
    let (status, e) = put_scene(addr, "?name=../x.glb", Some(TOKEN), &glb).await;
    assert_eq!(
        (status, e["code"].as_str()),
        (400, Some("bad_field")),
        "{e}"
    );
    assert_eq!(object_names(&mut editor).await, cornell, "nothing changed");

    let (status, r) = put_scene(addr, "?name=room.glb", Some(TOKEN), &glb).await;
    assert_eq!(status, 200, "{r}");
    assert_eq!(r["epoch"], 0);
    let room = object_names(&mut editor).await;
    assert_ne!(room, cornell);
    let h = wait_converged(addr).await;
    let seq = h["seq"].as_u64().unwrap();
    viewer
        .pump_until(|m| m.at == Some(seq) && m.converged())
        .await;
    assert!(viewer.seen.iter().any(|m| m["type"] == "pages"));
    let pages = r["pages"].as_array().unwrap().len();
    assert_eq!(viewer.mirror.pages.len(), pages);

    // The served lightmap is `kiln bake` of the uploaded file, bit for bit.
    let baked = dir.join("baked.exr");
    let o = Command::new(env!("CARGO_BIN_EXE_kiln"))
        .arg("bake")
        .args(SMALL)
        .arg(data("room_spots.glb"))
        .arg("--out")
        .arg(&baked)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (_, _, bake) = kiln::lightmap::export::read_exr(&baked).unwrap();
    let (_, served) = server_page(addr, 0).await;
    assert!(served.iter().any(|v| v[1] > 0.0));
    let differ = served.iter().zip(&bake).filter(|(a, b)| a != b).count();
    assert!(
        served.len() == bake.len() && differ == 0,
        "the server's lightmap differs from kiln bake at {differ} of {} texels ({} baked)",
        served.len(),
        bake.len()
    );
    assert!(bits(&viewer.mirror.pages[0].2) == bits(&served));

    // An edit on the uploaded scene, journaled after it.
    let ack = editor
        .request(
            json!({"type": "edit", "id": "dim", "edit": {"edit": "modify_light",
            "light": 0, "change": {"intensity": {"lumens": 300}}}}),
        )
        .await;
    assert_eq!(ack["type"], "ack", "{ack}");
    assert_eq!(ack["epoch"], 1);
    wait_converged(addr).await;
    let (_, edited) = server_page(addr, 0).await;
    assert!(bits(&edited) != bits(&served));
    for c in [editor, viewer] {
        c.close().await;
    }
    drop(child);
    let journal = dir.join("journal");
    assert!(
        journal.join("before-1/origin.json").exists(),
        "the cornell journal was kept"
    );

    // Restarted with the demo named, it serves the upload and its edit.
    let (child, addr) = serve(&dir, &["--demo", "cornell"]);
    let mut editor = Client::connect(addr).await;
    editor.hello("editor", Some(TOKEN)).await;
    assert_eq!(object_names(&mut editor).await, room);
    wait_converged(addr).await;
    let (_, restored) = server_page(addr, 0).await;
    assert!(
        bits(&restored) == bits(&edited),
        "the restart lost the upload or its edit"
    );
    editor.close().await;
    drop(child);

    // And `kiln replay` of the journal gives the same.
    let out = dir.join("replayed.exr");
    let o = Command::new(env!("CARGO_BIN_EXE_kiln"))
        .arg("replay")
        .arg(&journal)
        .args(["--device", "cpu", "--progress", "none", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (_, _, replayed) = kiln::lightmap::export::read_exr(&out).unwrap();
    assert!(bits(&replayed) == bits(&edited));
}

/// `kiln bake --journal` bakes the scene a server's edits led to from scratch, laid out as
/// the server laid it out, and gets the served lightmap bit for bit, every page: after a
/// move, a light's power, an added lightmapped box (charts in free space), a removed one and
/// a batch of two powers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_journal_bakes_from_scratch_to_the_served_lightmap() {
    let dir = out_dir("bake-journal");
    let (child, addr) = serve(&dir, &["--demo", "cornell"]);
    let mut editor = Client::connect(addr).await;
    editor.hello("editor", Some(TOKEN)).await;
    let edits = [
        json!({"edit": "move_object", "object": "tall_box", "transform": {"translation": [-0.3, 0.6, -0.3]}}),
        json!({"edit": "modify_light", "light": 0, "change": {"intensity": {"lumens": 6000}}}),
        json!({"edit": "add_object", "name": "cube", "mesh": "short_box", "materials": ["white"],
            "transform": {"translation": [0.3, 0.1, -0.4], "scale": [0.3, 0.3, 0.3]}}),
        json!({"edit": "add_object", "name": "gone", "mesh": "short_box", "materials": ["white"],
            "transform": {"translation": [-0.5, 0.1, 0.5], "scale": [0.2, 0.2, 0.2]}}),
        json!({"edit": "remove_object", "object": "gone"}),
    ];
    for (i, e) in edits.iter().enumerate() {
        let r = editor
            .request(json!({"type": "edit", "id": i, "edit": e}))
            .await;
        assert_eq!(r["type"], "ack", "{r}");
    }
    // Two powers in one batch, applied with no validation between: the paths end as if the
    // light had gone straight to the second.
    let r = editor
        .request(json!({"type": "edits", "id": "powers", "edits": [
            {"edit": "modify_light", "light": 0, "change": {"intensity": {"lumens": 30000}}},
            {"edit": "modify_light", "light": 0, "change": {"intensity": {"lumens": 7000}}}]}))
        .await;
    assert_eq!(r["type"], "ack", "{r}");
    wait_converged(addr).await;
    let mut served = Vec::new();
    let mut page = 0;
    loop {
        let (status, _, _) = http_get(addr, &format!("/lightmap/{page}.exr")).await;
        if status != 200 {
            break;
        }
        served.push(server_page(addr, page).await.1);
        page += 1;
    }
    assert!(served.iter().flatten().any(|v| v[1] > 0.0));
    editor.close().await;
    drop(child);
    let out = dir.join("baked.exr");
    let o = Command::new(env!("CARGO_BIN_EXE_kiln"))
        .arg("bake")
        .arg("--journal")
        .arg(dir.join("journal"))
        .args(["--device", "cpu", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (p, served) in served.iter().enumerate() {
        let file = kiln::lightmap::export::page_path(&out, p);
        let (_, _, baked) = kiln::lightmap::export::read_exr(&file).unwrap();
        let differ = served.iter().zip(&baked).filter(|(a, b)| a != b).count();
        assert!(
            baked.len() == served.len() && differ == 0,
            "page {p}: {differ} of {} texels differ from the served lightmap",
            served.len()
        );
    }
    // Flags that would change the settings are refused: the journal fixes them.
    let o = Command::new(env!("CARGO_BIN_EXE_kiln"))
        .arg("bake")
        .arg("--journal")
        .arg(dir.join("journal"))
        .args(["--paths", "10", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
