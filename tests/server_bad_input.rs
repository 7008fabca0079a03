//! The bad-input corpus: every malformed, out-of-range, unauthorized or oversize message gets
//! its documented error code (and field), the connection and server live on, and the scene,
//! journal and lightmap are exactly as before. Plus the decoder under arbitrary bytes.

mod server_support;

use kiln::scene::demo;
use kiln::server::protocol::{decode_client, Limits};
use kiln::server::{start, ServeOptions};
use proptest::prelude::*;
use serde_json::{json, Value};
use server_support::*;

/// A downlight of our own (LM-63-2002): 100 cd straight down, 80 at 45°, none sideways.
const DOWNLIGHT: &str = "IESNA:LM-63-2002\n[TEST] kiln server test\nTILT=NONE\n1 1000 1 3 1 1 2 0 0 0\n1 1 10\n0 45 90\n0\n100 80 0\n";

fn corpus() -> Vec<(String, &'static str, Option<&'static str>)> {
    let edit = |e: &str| format!(r#"{{"type":"edit","id":"c","edit":{e}}}"#);
    let mut c: Vec<(String, &'static str, Option<&'static str>)> = vec![
        ("{not json".into(), "bad_json", None),
        ("[1, 2]".into(), "bad_json", None),
        ("\"hello\"".into(), "bad_json", None),
        (r#"{"id":"c"}"#.into(), "unknown_type", Some("type")),
        (r#"{"type":7,"id":"c"}"#.into(), "unknown_type", Some("type")),
        (r#"{"type":"teleport","id":"c"}"#.into(), "unknown_type", Some("type")),
        (r#"{"type":"ping","id":"c","extra":1}"#.into(), "bad_field", None),
        (r#"{"type":"hello","id":"c","protocol":[1],"role":"viewer","tokens":"x"}"#.into(), "bad_field", None),
        // A string is a name: one the scene does not have is an unknown id; a value that is
        // neither a number nor a name is a bad field.
        (edit(r#"{"edit":"move_object","object":"six","transform":{"translation":[0,0,0]}}"#), "unknown_id", Some("edit.object")),
        (edit(r#"{"edit":"move_object","object":[6],"transform":{"translation":[0,0,0]}}"#), "bad_field", Some("edit.object")),
        (edit(r#"{"edit":"move_object","object":-1,"transform":{"translation":[0,0,0]}}"#), "bad_field", Some("edit.object")),
        (edit(r#"{"edit":"move_object","object":6,"transform":{"translation":[NaN,0,0]}}"#), "bad_json", None),
        (edit(r#"{"edit":"move_object","object":6,"transform":{"translation":[1e400,0,0]}}"#), "bad_json", None),
        (edit(r#"{"edit":"move_object","object":6,"transform":{"translation":[1e39,0,0]}}"#), "invalid_edit", Some("edit.transform.translation.x")),
        (edit(r#"{"edit":"move_object","object":6,"transform":{"translation":[0,0,0],"scale":[0,1,1]}}"#), "invalid_edit", Some("edit.transform.scale")),
        (edit(r#"{"edit":"move_object","object":6,"transform":{"translation":[0,0,0],"rotation":[0,0,0,2]}}"#), "invalid_edit", Some("edit.transform.rotation")),
        (edit(r#"{"edit":"move_object","object":99,"transform":{"translation":[0,0,0]}}"#), "unknown_id", Some("edit.object")),
        (edit(r#"{"edit":"modify_light","light":42,"change":{"intensity":{"lumens":10}}}"#), "unknown_id", Some("edit.light")),
        (edit(r#"{"edit":"modify_light","light":0,"change":{"intensity":{"lumens":-10}}}"#), "invalid_edit", None),
        (edit(r#"{"edit":"modify_light","light":0,"change":{"colour":[1,1,1]}}"#), "bad_field", Some("edit.change")),
        (r#"{"type":"edits","id":"c","edits":[{"edit":"remove_object","object":6},{"edit":"move_object","object":6,"transform":{"translation":"up"}}]}"#.into(), "bad_field", Some("edits[1].transform")),
        (edit(r#"{"edit":"add_object","name":"x","mesh":99,"transform":{"translation":[0,0,0]},"materials":[0]}"#), "unknown_id", Some("edit.mesh")),
        (edit(r#"{"edit":"remove_light","light":5}"#), "unknown_id", Some("edit.light")),
        (r#"{"type":"edits","id":"c","edits":[{"edit":"remove_object","object":6},{"edit":"remove_object","object":6}]}"#.into(), "unknown_id", Some("edits[1].object")),
        (r#"{"type":"probe","id":"c","points":[{"position":[0,0,0],"normal":[0,0,0]}]}"#.into(), "bad_field", Some("points[0].normal")),
        (r#"{"type":"subscribe","id":"c","encoding":"f32","pages":[5]}"#.into(), "bad_field", Some("pages[0]")),
        (r#"{"type":"subscribe","id":"c","encoding":"jpeg"}"#.into(), "bad_field", Some("encoding")),
        (r#"{"type":"subscribe","id":"c","encoding":"f32","region":{"x":0,"y":0,"width":0,"height":4}}"#.into(), "bad_field", Some("region")),
        (r#"{"type":"settings","id":"c","step_paths":0}"#.into(), "bad_field", Some("step_paths")),
        (r#"{"type":"set_profile","id":"c","light":0,"asset":"../secret.ies"}"#.into(), "bad_asset", Some("asset")),
        (r#"{"type":"set_profile","id":"c","light":0,"asset":"/etc/passwd"}"#.into(), "bad_asset", Some("asset")),
        (r#"{"type":"set_profile","id":"c","light":0,"asset":"sub/../../secret.ies"}"#.into(), "bad_asset", Some("asset")),
        (r#"{"type":"set_profile","id":"c","light":0,"asset":"missing.ies"}"#.into(), "bad_asset", Some("asset")),
        (r#"{"type":"set_profile","id":"c","light":77,"asset":"downlight.ies"}"#.into(), "unknown_id", Some("light")),
        (r#"{"type":"resync","id":"c"}"#.into(), "not_subscribed", None),
        (r#"{"type":"unsubscribe","id":"c"}"#.into(), "not_subscribed", None),
    ];
    // A mesh over the server's triangle limit (100 here).
    let indices: Vec<u32> = (0..101 * 3).map(|i| i % 3).collect();
    c.push((
        edit(&json!({"edit": "add_mesh", "name": "big", "positions": [[0,0,0],[1,0,0],[0,1,0]], "indices": indices}).to_string()),
        "limit_exceeded",
        Some("edit.indices"),
    ));
    let points: Vec<Value> = (0..11)
        .map(|_| json!({"position": [0,0,0], "normal": [0,1,0]}))
        .collect();
    c.push((
        json!({"type": "probe", "id": "c", "points": points}).to_string(),
        "limit_exceeded",
        Some("points"),
    ));
    c
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_message_gets_its_error_and_changes_nothing() {
    let base = std::env::temp_dir().join(format!("kiln-bad-input-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let assets = base.join("assets");
    std::fs::create_dir_all(assets.join("sub")).unwrap();
    std::fs::write(assets.join("downlight.ies"), DOWNLIGHT).unwrap();
    std::fs::write(base.join("secret.ies"), DOWNLIGHT).unwrap();
    let mut options = ServeOptions::new(demo::cornell(), "demo:cornell", settings());
    options.journal = Some(base.join("journal"));
    options.assets = Some(assets);
    options.limits = Limits {
        max_message_bytes: 64 << 10,
        messages_per_second: 100,
        max_mesh_triangles: 100,
        max_batch_edits: 50,
        max_probe_points: 10,
        ..Limits::default()
    };
    let server = start(options).await.unwrap();
    let addr = server.addr;
    let before = wait_converged(addr).await;
    let (_, lightmap_before) = server_page(addr, 0).await;
    let journal_file = base.join("journal/edits.jsonl");
    let journal_before = std::fs::read(&journal_file).unwrap_or_default();

    // Before hello, and the handshake's own failures.
    let mut c = Client::connect(addr).await;
    let r = c.request(json!({"type": "ping", "id": "c"})).await;
    assert_eq!(r["code"], "hello_required", "{r}");
    let r = c
        .request(json!({"type": "hello", "id": "c", "protocol": [7], "role": "viewer"}))
        .await;
    assert_eq!(
        (r["code"].as_str(), r["field"].as_str()),
        (Some("unsupported_protocol"), Some("protocol"))
    );
    let r = c
        .request(json!({"type": "hello", "id": "c", "protocol": [1], "role": "editor"}))
        .await;
    assert_eq!(r["code"], "unauthorized", "{r}");
    let r = c
        .request(json!({"type": "hello", "id": "c", "protocol": [1], "role": "editor", "token": "0123456789abcdef-wrong"}))
        .await;
    assert_eq!(r["code"], "unauthorized", "{r}");
    // A viewer may not edit or change settings.
    assert_eq!(c.hello("viewer", None).await["type"], "welcome");
    let r = c.request(move_edit("c")).await;
    assert_eq!(r["code"], "forbidden", "{r}");
    let r = c
        .request(json!({"type": "settings", "id": "c", "paused": true}))
        .await;
    assert_eq!(r["code"], "forbidden", "{r}");
    let r = c.request(json!({"type": "settings", "id": "q"})).await;
    assert_eq!(r["type"], "settings", "a viewer may read the settings: {r}");

    // The corpus, as an editor, on one connection.
    let mut e = Client::connect(addr).await;
    assert_eq!(
        e.hello("editor", Some(&server.token)).await["type"],
        "welcome"
    );
    for (text, code, field) in corpus() {
        e.send_text(&text).await;
        let r = match e.next().await {
            Incoming::Text(m) if m["type"] == "error" => m,
            other => panic!("{text}\n  answered {other:?}"),
        };
        assert_eq!(r["code"], code, "{text}\n  answered {r}");
        if let Some(f) = field {
            assert_eq!(r["field"], f, "{text}\n  answered {r}");
        }
        assert!(!r["message"].as_str().unwrap().is_empty());
    }
    // A binary frame from a client.
    e.send_binary(vec![1, 2, 3]).await;
    match e.next().await {
        Incoming::Text(m) => assert_eq!(m["code"], "binary_not_accepted"),
        other => panic!("{other:?}"),
    }
    // Still alive, and nothing changed.
    assert_eq!(
        e.request(json!({"type": "ping", "id": "alive"})).await["type"],
        "pong"
    );
    let after = wait_converged(addr).await;
    assert_eq!(after["epoch"], before["epoch"]);
    assert_eq!(after["journal_length"], 0);
    assert_eq!(
        std::fs::read(&journal_file).unwrap_or_default(),
        journal_before
    );
    let (_, lightmap_after) = server_page(addr, 0).await;
    assert!(lightmap_after == lightmap_before, "the lightmap changed");

    // An oversize message closes that connection with 1009; the server serves on.
    let mut big = Client::connect(addr).await;
    big.hello("viewer", None).await;
    big.send_text(&format!(
        r#"{{"type":"ping","id":"{}"}}"#,
        "x".repeat(70 << 10)
    ))
    .await;
    match big.next().await {
        Incoming::Closed(code) => assert!(code.is_none() || code == Some(1009), "{code:?}"),
        other => panic!("oversize message answered {other:?}"),
    }
    assert_eq!(
        e.request(json!({"type": "ping", "id": "alive2"})).await["type"],
        "pong"
    );

    // Over the rate limit: dropped with rate_limited, and the connection recovers.
    let mut fast = Client::connect(addr).await;
    fast.hello("viewer", None).await;
    for i in 0..300 {
        fast.send(json!({"type": "ping", "id": i})).await;
    }
    let (mut pongs, mut limited) = (0, 0);
    while pongs + limited < 300 {
        match fast.next().await {
            Incoming::Text(m) if m["type"] == "pong" => pongs += 1,
            Incoming::Text(m) if m["code"] == "rate_limited" => limited += 1,
            other => panic!("{other:?}"),
        }
    }
    assert!(
        limited > 0 && pongs >= 100,
        "{pongs} pongs, {limited} limited"
    );
    tokio::time::sleep(std::time::Duration::from_millis(500)).await;
    assert_eq!(
        fast.request(json!({"type": "ping", "id": "later"})).await["type"],
        "pong"
    );

    // HTTP: unknown pages and bad probe bodies are clear errors.
    assert_eq!(http_get(addr, "/lightmap/9.exr").await.0, 404);
    assert_eq!(
        http_get(addr, "/lightmap/..%2F..%2Fetc%2Fpasswd").await.0,
        404
    );
    let (status, _, body) = http_request(
        addr,
        "POST",
        "/probe",
        br#"{"points":[{"position":[0,0],"normal":[0,1,0]}]}"#,
    )
    .await;
    assert_eq!(status, 400);
    assert!(
        String::from_utf8_lossy(&body).contains("points[0].position"),
        "{}",
        String::from_utf8_lossy(&body)
    );

    // The asset directory works for a good name: the profile edit is journaled as data.
    let r = e
        .request(json!({"type": "set_profile", "id": "ies", "light": 0, "asset": "downlight.ies"}))
        .await;
    assert_eq!(r["type"], "ack", "{r}");
    let journal = std::fs::read_to_string(&journal_file).unwrap();
    assert!(
        journal.contains("\"photometric\"") && !journal.contains("downlight.ies"),
        "{journal}"
    );

    for c in [c, e, fast] {
        c.close().await;
    }
    server.stop().await;
    std::fs::remove_dir_all(&base).unwrap();
}

fn move_edit(id: &str) -> Value {
    json!({"type": "edit", "id": id, "edit": {"edit": "move_object", "object": 6,
        "transform": {"translation": [0.1, 0.3, 0.35]}}})
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    /// Arbitrary bytes never panic the decoder; they decode or give a coded error.
    #[test]
    fn the_decoder_takes_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        let _ = decode_client(&bytes);
        let _ = kiln::server::frame::decode(&bytes);
    }

    /// Mutated valid messages: every byte flip still decodes or errs, never panics.
    #[test]
    fn mutated_messages_decode_or_err(i in 0usize..200, b in any::<u8>(), which in 0usize..4) {
        let valid = [
            r#"{"type":"hello","id":1,"protocol":[1],"role":"editor","token":"abcdefabcdefabcdef"}"#,
            r#"{"type":"edit","id":"e","edit":{"edit":"move_object","object":6,"transform":{"translation":[0.1,0.3,0.35]}}}"#,
            r#"{"type":"subscribe","id":2,"encoding":"f16","pages":[0],"region":{"x":0,"y":0,"width":4,"height":4}}"#,
            r#"{"type":"probe","id":3,"points":[{"position":[0,0,0],"normal":[0,1,0]}],"source":"lightmap"}"#,
        ];
        let mut m = valid[which].as_bytes().to_vec();
        let i = i % m.len();
        m[i] = b;
        match decode_client(&m) {
            Ok(_) => {}
            Err((_, e)) => prop_assert!(!e.message.is_empty()),
        }
    }
}
