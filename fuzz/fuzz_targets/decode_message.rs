//! The websocket message decoder on arbitrary bytes: it must return a message or a coded
//! error, never panic; a message that decodes must survive re-encoding its edit.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    match kiln::server::protocol::decode_client(data) {
        Ok(kiln::server::protocol::ClientMessage::Edit(m)) => {
            let json = serde_json::to_string(&m.edit).expect("edits serialize");
            let back: kiln::scene::Edit = serde_json::from_str(&json).expect("and parse back");
            assert_eq!(back, m.edit);
        }
        Ok(_) => {}
        Err((_, e)) => assert!(!e.message.is_empty()),
    }
});
