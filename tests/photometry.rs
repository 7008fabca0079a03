//! IES LM-63 parsing and flux integration, on small files written here and, when the shared
//! folder is present, on real manufacturer files against their reference lumens.

mod common;

use kiln::scene::photometry::{PhotometricTable, PhotometricType};
use std::path::Path;

/// An isotropic 100 cd source in LM-63-2002 form, axial symmetry, uneven vertical steps.
const AXIAL_2002: &str = "IESNA:LM-63-2002\r\n[TEST] kiln unit test\r\n[MANUFAC] nobody\r\n[MORE] second line\r\nTILT=NONE\r\n1 1000 1 4 1 1 2 0 0 0\r\n1 1 10\r\n0 30 90 180\r\n0\r\n100 100 100 100\r\n";

/// LM-63-1995, quadrant symmetry (0..90), feet units, comma separated values.
const QUADRANT_1995: &str = "IESNA:LM-63-1995\n[TEST] q\nTILT=NONE\n1,-1,2.0,3,3,1,1,1,2,0\n1.0,1.0,50\n0,45,90\n0,45,90\n10,20,0\n30,40,0\n50,60,0\n";

/// LM-63-2019 with a full 0..360 horizontal range not closed at 360 and TILT=INCLUDE.
const FULL_2019: &str = "IES:LM-63-2019\n[TEST] f\n[ISSUEDATE] 2026-01-01\nTILT=INCLUDE\n1\n2\n0 90\n1 1\n1 -1 1 2 4 1 2 0 0 0\n1 1 20\n0 90\n0 90 180 270\n100 0\n100 0\n100 0\n100 0\n";

/// LM-63-1986: no version line, free text before TILT.
const OLD_1986: &str =
    "Some luminaire\nTILT=NONE\n1 1000 1 2 1 1 2 0 0 0\n1 1 10\n0 180\n0\n50 50\n";

/// Type B, symmetric horizontal 0..90 (mirrored), vertical -90..90.
const TYPE_B: &str = "IESNA:LM-63-2002\nTILT=NONE\n1 -1 1 3 2 2 2 0 0 0\n1 1 10\n-90 0 90\n0 90\n10 10 10\n10 10 10\n";

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

#[test]
fn lm63_2002_axial_table_and_flux() {
    let t = PhotometricTable::parse_ies(AXIAL_2002).unwrap();
    let h = t.header.as_ref().unwrap();
    assert_eq!(h.version, "LM-63-2002");
    assert_eq!(
        h.keywords[1],
        ("MANUFAC".to_string(), "nobody\nsecond line".to_string())
    );
    assert_eq!(t.photometric_type, PhotometricType::C);
    assert_eq!(t.vertical_angles, vec![0.0, 30.0, 90.0, 180.0]);
    assert_eq!(t.candela, vec![100.0; 4]);
    // Isotropic 100 cd: Φ = 4π · 100.
    assert!(rel(t.luminous_flux(), 400.0 * std::f64::consts::PI) < 1e-9);
}

#[test]
fn lm63_1995_quadrant_applies_multiplier_and_symmetry() {
    let t = PhotometricTable::parse_ies(QUADRANT_1995).unwrap();
    assert_eq!(t.header.as_ref().unwrap().version, "LM-63-1995");
    // Multiplier 2 applies to every value; rows are per horizontal angle.
    assert_eq!(
        t.candela,
        vec![20.0, 40.0, 0.0, 60.0, 80.0, 0.0, 100.0, 120.0, 0.0]
    );
    assert!((t.header.as_ref().unwrap().width_m - 0.3048).abs() < 1e-12);
    // Quadrant symmetry: C=135° mirrors C=45°, C=300° mirrors C=60°.
    assert!((t.candela_at(135.0, 45.0) - t.candela_at(45.0, 45.0)).abs() < 1e-9);
    assert!((t.candela_at(300.0, 10.0) - t.candela_at(60.0, 10.0)).abs() < 1e-9);
    // Flux: exact integral is cross-checked against a fine numerical quadrature.
    let mut numeric = 0.0;
    let (nc, ng) = (720, 720);
    for i in 0..nc {
        for j in 0..ng {
            let c = (i as f64 + 0.5) * 360.0 / nc as f64;
            let g = (j as f64 + 0.5) * 180.0 / ng as f64;
            let dw = (360.0f64 / nc as f64).to_radians()
                * (180.0f64 / ng as f64).to_radians()
                * g.to_radians().sin();
            numeric += t.candela_at(c, g) * dw;
        }
    }
    assert!(
        rel(t.luminous_flux(), numeric) < 1e-3,
        "{} vs {numeric}",
        t.luminous_flux()
    );
}

#[test]
fn lm63_2019_full_range_wraps_and_tilt_include_is_read() {
    let t = PhotometricTable::parse_ies(FULL_2019).unwrap();
    assert_eq!(t.header.as_ref().unwrap().version, "LM-63-2019");
    assert_eq!(t.header.as_ref().unwrap().tilt, "INCLUDE");
    assert_eq!(t.horizontal_angles, vec![0.0, 90.0, 180.0, 270.0]);
    // 100 cd at nadir falling linearly to 0 at 90°, in every plane: Φ = 2π·100·∫(1−γ/(π/2)) sinγ dγ.
    let expected = 2.0 * std::f64::consts::PI * 100.0 * (1.0 - 2.0 / std::f64::consts::PI);
    assert!(rel(t.luminous_flux(), expected) < 1e-9);
    // Between 270° and 360° the table wraps back to C0.
    assert!((t.candela_at(315.0, 0.0) - 100.0).abs() < 1e-9);
}

#[test]
fn lm63_1986_without_version_line() {
    let t = PhotometricTable::parse_ies(OLD_1986).unwrap();
    assert_eq!(t.header.as_ref().unwrap().version, "LM-63-1986");
    assert!(rel(t.luminous_flux(), 200.0 * std::f64::consts::PI) < 1e-9);
}

#[test]
fn type_b_mirrored_flux() {
    let t = PhotometricTable::parse_ies(TYPE_B).unwrap();
    assert_eq!(t.photometric_type, PhotometricType::B);
    // Constant 10 cd over H ∈ [−90°, 90°], V ∈ [−90°, 90°]: the front hemisphere, 2π sr.
    assert!(rel(t.luminous_flux(), 20.0 * std::f64::consts::PI) < 1e-9);
}

#[test]
fn bad_files_name_the_line() {
    let bad_value = AXIAL_2002.replace("100 100 100 100", "100 abc 100 100");
    let e = PhotometricTable::parse_ies(&bad_value).unwrap_err();
    assert_eq!(e.line, 10, "{e}");
    assert!(e.to_string().contains("'abc'"), "{e}");

    let truncated = AXIAL_2002.replace("100 100 100 100\r\n", "100 100\r\n");
    let e = PhotometricTable::parse_ies(&truncated).unwrap_err();
    assert!(e.to_string().contains("file ends"), "{e}");

    let descending = AXIAL_2002.replace("0 30 90 180", "0 90 30 180");
    let e = PhotometricTable::parse_ies(&descending).unwrap_err();
    assert_eq!(e.line, 8);
    assert!(e.message.contains("ascending"));

    let negative = AXIAL_2002.replace("100 100 100 100", "100 -5 100 100");
    assert!(PhotometricTable::parse_ies(&negative)
        .unwrap_err()
        .message
        .contains("negative"));

    let no_tilt = "IESNA:LM-63-2002\n[TEST] x\n1 2 3\n";
    assert!(PhotometricTable::parse_ies(no_tilt)
        .unwrap_err()
        .message
        .contains("TILT"));

    let tilt_file = AXIAL_2002.replace("TILT=NONE", "TILT=lamp.tlt");
    let e = PhotometricTable::parse_ies(&tilt_file).unwrap_err();
    assert_eq!(e.line, 5);

    let huge = AXIAL_2002.replace("1 1000 1 4 1 1", "1 1000 1 4000000 1 1");
    assert!(PhotometricTable::parse_ies(&huge)
        .unwrap_err()
        .message
        .contains("number of vertical angles"));

    let type_a = AXIAL_2002.replace("1 1000 1 4 1 1 2", "1 1000 1 4 1 3 2");
    assert!(PhotometricTable::parse_ies(&type_a)
        .unwrap_err()
        .message
        .contains("Type A"));
}

/// Reference lumens from ../shared/ies/README.md (Photometric Toolbox, 10° zonal method).
#[test]
fn shared_manufacturer_files_match_reference_lumens() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/ies");
    if !dir.exists() {
        eprintln!("../shared/ies not present: reference-lumen check skipped");
        return;
    }
    for (file, reference) in [
        ("1.ies", 9217.18),
        ("3.ies", 13359.57),
        ("5.ies", 753.8),
        ("7.ies", 531.98),
    ] {
        let text = String::from_utf8_lossy(&std::fs::read(dir.join(file)).unwrap()).into_owned();
        let t = PhotometricTable::parse_ies(&text).unwrap();
        let lm = t.luminous_flux();
        assert!(
            rel(lm, reference) < 0.005,
            "{file}: {lm} lm vs reference {reference}"
        );
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"))
            .args(["inspect", "--json"])
            .arg(dir.join(file))
            .output()
            .unwrap();
        assert!(out.status.success());
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert!(rel(v["total_lumens"].as_f64().unwrap(), reference) < 0.005);
        assert_eq!(v["header"]["version"], "LM-63-2002");
    }
}

/// A EULUMDAT file: axial symmetry, 100 cd/klm everywhere, one lamp set of 2000 lm.
fn eulumdat(symmetry: u32, values: &[f64]) -> String {
    let mut l: Vec<String> = vec![
        "kiln test".into(),
        "1".into(),
        symmetry.to_string(),
        "4".into(),
        "90".into(),
        "3".into(),
        "90".into(),
        "report".into(),
        "luminaire".into(),
        "number".into(),
        "file.ldt".into(),
        "2026-12-12".into(),
        "100".into(),
        "100".into(),
        "50".into(),
        "90".into(),
        "90".into(),
        "0".into(),
        "0".into(),
        "0".into(),
        "0".into(),
        "100".into(),
        "80".into(),
        "1.0".into(),
        "0".into(),
        "1".into(),
        "1".into(),
        "LED".into(),
        "2000".into(),
        "3000".into(),
        "90".into(),
        "20".into(),
    ];
    l.extend((0..10).map(|_| "0.5".to_string()));
    l.extend(["0", "90", "180", "270"].map(String::from));
    l.extend(["0", "90", "180"].map(String::from));
    l.extend(values.iter().map(|v| v.to_string()));
    l.join("\r\n")
}

#[test]
fn eulumdat_axial_and_quadrant() {
    let t = PhotometricTable::parse_eulumdat(&eulumdat(1, &[100.0, 100.0, 100.0])).unwrap();
    assert_eq!(t.horizontal_angles, vec![0.0]);
    assert_eq!(t.vertical_angles, vec![0.0, 90.0, 180.0]);
    // 100 cd/klm × 2000 lm = 200 cd everywhere: Φ = 4π · 200.
    assert!(rel(t.luminous_flux(), 800.0 * std::f64::consts::PI) < 1e-9);
    // Symmetry 4 stores C0 and C90 only.
    let q = PhotometricTable::parse_eulumdat(&eulumdat(4, &[100.0, 50.0, 0.0, 100.0, 50.0, 0.0]))
        .unwrap();
    assert_eq!(q.horizontal_angles, vec![0.0, 90.0]);
    assert!((q.candela_at(270.0, 90.0) - 100.0).abs() < 1e-9);
}

#[test]
fn eulumdat_errors_name_the_line() {
    let bad = eulumdat(1, &[100.0, 100.0, 100.0]).replace("\r\n2000\r\n", "\r\nlots\r\n");
    let e = PhotometricTable::parse_eulumdat(&bad).unwrap_err();
    assert_eq!(e.line, 29, "{e}");
    let short = eulumdat(1, &[100.0]);
    assert!(PhotometricTable::parse_eulumdat(&short)
        .unwrap_err()
        .message
        .contains("file ends"));
    let sym = eulumdat(9, &[1.0, 1.0, 1.0]);
    assert_eq!(PhotometricTable::parse_eulumdat(&sym).unwrap_err().line, 3);
}

/// Any mutation of a valid file parses or fails with an error; never a panic.
#[test]
fn mutated_files_never_panic() {
    use proptest::prelude::*;
    let mut runner = common::mutation_runner(500);
    let base = QUADRANT_1995.as_bytes().to_vec();
    let ldt = eulumdat(4, &[100.0, 50.0, 0.0, 100.0, 50.0, 0.0]).into_bytes();
    let strategy = (
        prop::collection::vec((0..base.len(), 0u8..128), 1..6),
        prop::collection::vec((0..ldt.len(), 0u8..128), 1..6),
    );
    runner
        .run(&strategy, |(a, b)| {
            let mut x = base.clone();
            for (i, c) in a {
                x[i] = c;
            }
            let mut y = ldt.clone();
            for (i, c) in b {
                y[i] = c;
            }
            let r = std::panic::catch_unwind(|| {
                let t = PhotometricTable::parse_ies(&String::from_utf8_lossy(&x));
                if let Ok(t) = &t {
                    assert!(t.luminous_flux().is_finite());
                }
                let u = PhotometricTable::parse_eulumdat(&String::from_utf8_lossy(&y));
                if let Ok(u) = &u {
                    assert!(u.luminous_flux().is_finite());
                }
            });
            prop_assert!(r.is_ok());
            Ok(())
        })
        .unwrap();
}

/// `kiln inspect` reads a EULUMDAT file as one (it went to the glTF loader): 100 cd/klm
/// everywhere of a 2000 lm lamp set is 200 cd, 4π·200 lm.
#[test]
fn inspect_reads_eulumdat_files() {
    let dir = std::env::temp_dir().join(format!("kiln-inspect-ldt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("axial.LDT");
    std::fs::write(&file, eulumdat(1, &[100.0, 100.0, 100.0])).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"))
        .args(["inspect", "--json"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(
        (v["peak_candela"].as_f64().unwrap() - 200.0).abs() < 1e-6,
        "{v}"
    );
    let lumens = v["total_lumens"].as_f64().unwrap();
    assert!(
        rel(lumens, 4.0 * std::f64::consts::PI * 200.0) < 0.005,
        "{lumens}"
    );
    let text = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"))
        .arg("inspect")
        .arg(&file)
        .output()
        .unwrap();
    assert!(text.status.success());
    assert!(String::from_utf8_lossy(&text.stdout).contains("EULUMDAT"));
    std::fs::remove_dir_all(&dir).ok();
}
