//! Assets clients name (photometric files for light profiles) resolve inside the server's
//! `--assets` directory only: a name is one or more plain path components, and the resolved
//! file, symlinks followed, must still lie inside the directory. The loaded asset becomes a
//! concrete edit before it is journaled, so a journal never depends on the asset directory.

use super::protocol::{ErrorCode, ProtocolError};
use crate::scene::photometry::PhotometricTable;
use crate::scene::{EmissionProfile, Intensity, LightChange, LightId, SceneState};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Largest asset file read.
pub const MAX_ASSET_BYTES: u64 = 16 << 20;

fn bad(message: impl Into<String>) -> ProtocolError {
    ProtocolError::field(ErrorCode::BadAsset, "asset", message)
}

/// The file an asset name means, or why it is refused.
pub fn resolve(dir: Option<&Path>, name: &str) -> Result<PathBuf, ProtocolError> {
    let Some(dir) = dir else {
        return Err(bad(
            "this server has no asset directory (start it with --assets DIR)",
        ));
    };
    if name.is_empty() || name.len() > 255 {
        return Err(bad("an asset name is 1 to 255 bytes"));
    }
    let plain = |c: &str| {
        !c.is_empty()
            && c != "."
            && c != ".."
            && c.chars()
                .all(|ch| ch.is_ascii_alphanumeric() || "._- ".contains(ch))
    };
    if name.starts_with('/') || !name.split('/').all(plain) {
        return Err(bad(format!(
            "`{name}` is not a plain relative name (letters, digits, . _ - and / between names; no `..`)"
        )));
    }
    let root = dir
        .canonicalize()
        .map_err(|e| bad(format!("asset directory: {e}")))?;
    let path = root.join(name);
    let real = path
        .canonicalize()
        .map_err(|_| bad(format!("no asset `{name}`")))?;
    if !real.starts_with(&root) {
        return Err(bad(format!("`{name}` leads outside the asset directory")));
    }
    let meta = std::fs::metadata(&real).map_err(|e| bad(format!("`{name}`: {e}")))?;
    if !meta.is_file() {
        return Err(bad(format!("`{name}` is not a file")));
    }
    if meta.len() > MAX_ASSET_BYTES {
        return Err(bad(format!(
            "`{name}` is {} bytes; assets are at most {MAX_ASSET_BYTES}",
            meta.len()
        )));
    }
    Ok(real)
}

/// The photometric profile in asset `name` (.ies or .ldt), read and parsed (off the gate:
/// the file read is the slow part).
pub fn load_profile(
    dir: Option<&Path>,
    name: &str,
) -> Result<Arc<PhotometricTable>, ProtocolError> {
    let path = resolve(dir, name)?;
    let text = std::fs::read(&path).map_err(|e| bad(format!("`{name}`: {e}")))?;
    let text = String::from_utf8_lossy(&text);
    let lower = name.to_ascii_lowercase();
    let table = if lower.ends_with(".ies") {
        PhotometricTable::parse_ies(&text)
    } else if lower.ends_with(".ldt") {
        PhotometricTable::parse_eulumdat(&text)
    } else {
        return Err(bad(format!("`{name}`: profiles are .ies or .ldt files")));
    }
    .map_err(|e| bad(format!("`{name}`: {e}")))?;
    Ok(Arc::new(table))
}

/// The edit that gives `light` a loaded profile, built on `state` — the scene every
/// accepted edit leaves (the gate's), so it neither undoes an edit accepted a moment before
/// nor misses a light created a moment before. A light given in lumens keeps its lumens
/// (the new profile's shape spreads them); other intensities keep their value.
pub fn profile_edit(
    table: Arc<PhotometricTable>,
    light: LightId,
    state: &SceneState,
) -> Result<crate::scene::Edit, ProtocolError> {
    let Some(current) = state.lights.get(&light) else {
        return Err(ProtocolError::field(
            ErrorCode::UnknownId,
            "light",
            format!("no light with id {light}"),
        ));
    };
    Ok(crate::scene::Edit::ModifyLight {
        light: light.into(),
        change: LightChange {
            profile: Some(EmissionProfile::Photometric(table)),
            intensity: match current.intensity {
                i @ Intensity::Lumens(_) => Some(i),
                _ => None,
            },
            ..Default::default()
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_stay_inside_the_directory() {
        let base = std::env::temp_dir().join(format!("kiln-assets-{}", std::process::id()));
        let dir = base.join("assets");
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        std::fs::write(dir.join("sub/a.ies"), "x").unwrap();
        std::fs::write(base.join("secret.ies"), "x").unwrap();
        #[cfg(unix)]
        std::os::unix::fs::symlink(base.join("secret.ies"), dir.join("link.ies")).unwrap();
        assert!(resolve(Some(&dir), "sub/a.ies").is_ok());
        for name in [
            "../secret.ies",
            "sub/../../secret.ies",
            "/etc/passwd",
            "",
            "sub//a.ies",
            "a\\..\\b",
            "missing.ies",
            "sub",
        ] {
            let e = resolve(Some(&dir), name).unwrap_err();
            assert_eq!(e.code, ErrorCode::BadAsset, "{name}");
        }
        #[cfg(unix)]
        assert!(resolve(Some(&dir), "link.ies")
            .unwrap_err()
            .message
            .contains("outside"));
        assert!(resolve(None, "sub/a.ies").is_err());
        std::fs::remove_dir_all(&base).unwrap();
    }
}
