//! The examples in `proto/examples` (recorded from a real server session) stay true: every
//! client message decodes and matches `client.json`, every server message matches
//! `server.json`, and the example journal is a valid edit log whose lines match the edit schema.

mod server_support;

use serde_json::Value;
use server_support::{assert_valid, validator};

fn example(name: &str) -> Vec<Value> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("proto/examples")
        .join(name);
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn example_sessions_match_the_schemas_and_the_decoder() {
    let client = validator("client.json");
    let server = validator("server.json");
    for name in ["editor-session.json", "viewer-session.json"] {
        let log = example(name);
        assert!(log.len() > 4);
        for step in log {
            let Some(m) = step.get("message") else {
                assert!(step["binary_frame_bytes"].as_u64().unwrap() >= 40);
                continue;
            };
            if step["from"] == "client" {
                assert_valid(&client, m);
                kiln::server::protocol::decode_client(m.to_string().as_bytes())
                    .unwrap_or_else(|e| panic!("{name}: {m} does not decode: {e:?}"));
            } else {
                assert_valid(&server, m);
            }
        }
    }
}

/// The schemas are strict, not vacuous: wrong messages fail them.
#[test]
fn the_schemas_reject_wrong_messages() {
    let client = validator("client.json");
    let server = validator("server.json");
    for bad in [
        serde_json::json!({"type": "ping", "extra": 1}),
        serde_json::json!({"type": "subscribe", "encoding": "jpeg"}),
        serde_json::json!({"type": "edit", "edit": {"edit": "move_object", "object": -1,
            "transform": {"translation": [0, 0, 0]}}}),
    ] {
        assert!(!client.is_valid(&bad), "client schema took {bad}");
    }
    for bad in [
        serde_json::json!({"type": "error", "id": null, "code": "nope", "message": "x"}),
        serde_json::json!({"type": "pong", "id": 1, "seq": 1}),
    ] {
        assert!(!server.is_valid(&bad), "server schema took {bad}");
    }
}

#[test]
fn the_example_journal_is_an_edit_log() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("proto/examples/journal.jsonl");
    let log = kiln::journal::read_edits_file(&path).unwrap();
    assert!(log.edits.len() >= 3 && log.torn_tail.is_none());
    // Written as the server writes it: every edit in a checksummed record.
    assert!(log.records >= 2 && log.unverified == 0, "{log:?}");
    let edit_schema = jsonschema::options()
        .with_resource(
            "https://kiln.invalid/proto/common.json",
            jsonschema::Resource::from_contents(
                serde_json::from_str(
                    &std::fs::read_to_string(
                        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                            .join("proto/schema/common.json"),
                    )
                    .unwrap(),
                )
                .unwrap(),
            )
            .unwrap(),
        )
        .build(&serde_json::json!({"$ref": "https://kiln.invalid/proto/common.json#/$defs/edit"}))
        .unwrap();
    for e in &log.edits {
        assert_valid(&edit_schema, &serde_json::to_value(&e.edit).unwrap());
    }
}
