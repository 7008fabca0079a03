//! The `POST /probe` body parser on arbitrary bytes: a checked body or a JSON error with one
//! of the documented codes and statuses, never a panic; an accepted body is within the
//! point limit with finite coordinates and non-zero normals.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    match kiln::server::http::parse_probe_body(data, 64) {
        Ok(body) => {
            assert!(body.points.len() <= 64);
            for p in &body.points {
                assert!(p.position.iter().chain(&p.normal).all(|x| x.is_finite()));
                assert!(p.normal.iter().any(|x| *x != 0.0));
            }
        }
        Err(e) => {
            assert!(matches!(
                (e.status.as_u16(), e.code),
                (400, "bad_json") | (400, "bad_field") | (413, "limit_exceeded")
            ));
            assert!(!e.message.is_empty());
        }
    }
});
