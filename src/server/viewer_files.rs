//! The web viewer's files (`clients/viewer`), embedded in the binary so a server needs no
//! network and no files beside it to serve its viewer. three.js is vendored from npm
//! (`clients/viewer/vendor.sh`); the page finds it through its import map.

/// One embedded file: its path under `/viewer/`, MIME type and bytes.
pub struct ViewerFile {
    pub path: &'static str,
    pub mime: &'static str,
    pub bytes: &'static [u8],
}

macro_rules! viewer_files {
    ($(($path:literal, $mime:expr)),* $(,)?) => {
        &[$(ViewerFile {
            path: $path,
            mime: $mime,
            bytes: include_bytes!(concat!("../../clients/viewer/", $path)),
        }),*]
    };
}

const JS: &str = "text/javascript; charset=utf-8";

/// Every file the page loads. `index.html` is served at `/` as well.
pub const FILES: &[ViewerFile] = viewer_files![
    ("index.html", "text/html; charset=utf-8"),
    ("viewer.css", "text/css; charset=utf-8"),
    ("js/main.js", JS),
    ("js/stream.js", JS),
    ("js/lightmaps.js", JS),
    ("js/surface.js", JS),
    ("js/view3d.js", JS),
    ("js/atlas.js", JS),
    ("js/editing.js", JS),
    ("js/progress.js", JS),
    ("vendor/three/three.module.js", JS),
    ("vendor/three/three.core.js", JS),
    ("vendor/three/addons/loaders/GLTFLoader.js", JS),
    ("vendor/three/addons/utils/BufferGeometryUtils.js", JS),
    ("vendor/three/addons/utils/SkeletonUtils.js", JS),
    ("vendor/three/addons/controls/OrbitControls.js", JS),
    ("vendor/three/addons/controls/TransformControls.js", JS),
    ("vendor/three/LICENSE", "text/plain; charset=utf-8"),
];

/// The embedded file at `path` (relative to `/viewer/`), if there is one.
pub fn find(path: &str) -> Option<&'static ViewerFile> {
    FILES.iter().find(|f| f.path == path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_script_is_served_as_javascript_and_unknown_paths_are_not_found() {
        for f in FILES.iter().filter(|f| f.path.ends_with(".js")) {
            assert_eq!(f.mime, JS, "{}", f.path);
            assert!(!f.bytes.is_empty(), "{}", f.path);
        }
        assert!(find("js/main.js").is_some());
        assert!(find("../Cargo.toml").is_none());
        assert!(find("vendor/three/missing.js").is_none());
    }
}
