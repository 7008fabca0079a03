//! The journal reader on arbitrary text: it must return a log or a `line: why` error, never
//! panic; a torn tail it reports must start at a line of the text, and the text before it
//! must read back as the same edits with nothing torn (what recovery leaves on disk).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match kiln::journal::read_edits(text) {
        Ok(log) => {
            assert!(log.unverified <= log.edits.len());
            if let Some(offset) = log.torn_offset {
                let offset = offset as usize;
                assert!(offset <= text.len() && text.is_char_boundary(offset));
                assert!(offset == 0 || text.as_bytes()[offset - 1] == b'\n');
                let kept = kiln::journal::read_edits(&text[..offset]).expect("the kept part reads");
                assert!(kept.torn_tail.is_none());
                assert_eq!(kept.edits, log.edits);
                assert_eq!(kept.records, log.records);
            }
        }
        Err((line, why)) => {
            assert!(line >= 1 && line <= text.lines().count().max(1) + 1);
            assert!(!why.is_empty());
        }
    }
});
