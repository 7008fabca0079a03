//! The HTTP side: the websocket upgrade, health, metrics, lightmap and scene downloads, probes
//! and the web viewer. Every handler reads the published state; none waits on the engine but
//! `POST /probe`, which asks the engine thread like a websocket probe does.

use super::protocol::{ProbePoint, ProbeSource};
use super::App;
use axum::body::Bytes;
use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use serde::Deserialize;
use serde_json::json;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;

pub fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/", get(viewer))
        .route("/viewer/{*file}", get(viewer_file))
        .route("/ws", get(websocket))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .route("/lightmap/{file}", get(lightmap_page))
        .route("/scene.glb", get(scene_glb))
        .route("/lightmap/uvs.json", get(lightmap_uvs))
        .route(
            "/scene",
            axum::routing::put(put_scene).layer(axum::extract::DefaultBodyLimit::max(
                app.limits.max_scene_bytes,
            )),
        )
        .route("/probe", post(probe))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(axum::extract::DefaultBodyLimit::max(MAX_BODY_BYTES))
        .layer(axum::middleware::from_fn_with_state(app.clone(), cors))
        .with_state(app)
}

/// The origins whose web apps may read the HTTP endpoints (`--cors-origin`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CorsOrigins {
    /// Any origin (`Access-Control-Allow-Origin: *`), the default.
    Any,
    /// These origins only (`scheme://host[:port]`, compared exactly); the allowed one is
    /// echoed with `Vary: Origin`. Empty: no cross-origin reads.
    Only(Vec<String>),
}

impl CorsOrigins {
    /// `*` for any origin, `none` for none, else origins such as `https://viewer.example`
    /// (each a scheme, a host and an optional port, no path).
    pub fn parse(values: &[String]) -> Result<CorsOrigins, String> {
        if values.is_empty() || values.iter().any(|v| v == "*") {
            return Ok(CorsOrigins::Any);
        }
        let mut out = Vec::new();
        for v in values.iter().filter(|v| v.as_str() != "none") {
            let rest = v
                .strip_prefix("https://")
                .or_else(|| v.strip_prefix("http://"))
                .ok_or_else(|| {
                    format!("--cors-origin {v}: an origin starts with http:// or https://")
                })?;
            if rest.is_empty() || rest.contains('/') || rest.contains(char::is_whitespace) {
                return Err(format!(
                    "--cors-origin {v}: an origin is scheme://host[:port], with no path"
                ));
            }
            out.push(v.trim_end_matches('/').to_string());
        }
        Ok(CorsOrigins::Only(out))
    }
}

/// Cross-origin access for web apps on other origins (a viewer embedded in a page, a
/// lighting dashboard): the endpoints are read-only or, `POST /probe`, ask nothing of an
/// editor, so by default any origin may read them; `--cors-origin` names the only ones that
/// may. `X-Kiln-Seq` is readable. `PUT /scene` is not among the preflight's methods, so no
/// browser page of another origin can upload. A preflight
/// (`OPTIONS`) is answered here, before routing. The websocket is not subject to CORS; its
/// editors prove themselves with the token.
async fn cors(
    State(app): State<Arc<App>>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    use axum::http::{HeaderValue, Method};
    let preflight = request.method() == Method::OPTIONS;
    let allowed = match &app.cors {
        CorsOrigins::Any => Some(HeaderValue::from_static("*")),
        CorsOrigins::Only(list) => request
            .headers()
            .get(header::ORIGIN)
            .filter(|o| list.iter().any(|l| o.as_bytes() == l.as_bytes()))
            .cloned(),
    };
    let mut response = if preflight {
        let mut r = StatusCode::NO_CONTENT.into_response();
        let h = r.headers_mut();
        h.insert(
            header::ACCESS_CONTROL_ALLOW_METHODS,
            HeaderValue::from_static("GET, POST, OPTIONS"),
        );
        h.insert(
            header::ACCESS_CONTROL_ALLOW_HEADERS,
            HeaderValue::from_static("content-type"),
        );
        h.insert(
            header::ACCESS_CONTROL_MAX_AGE,
            HeaderValue::from_static("600"),
        );
        r
    } else {
        next.run(request).await
    };
    let h = response.headers_mut();
    if matches!(app.cors, CorsOrigins::Only(_)) {
        h.append(header::VARY, HeaderValue::from_static("origin"));
    }
    let Some(origin) = allowed else {
        return response;
    };
    h.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, origin);
    h.insert(
        header::ACCESS_CONTROL_EXPOSE_HEADERS,
        HeaderValue::from_static("x-kiln-seq"),
    );
    response
}

/// Largest HTTP request body (`POST /probe`).
const MAX_BODY_BYTES: usize = 8 << 20;

/// The `name` of an uploaded scene.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneQuery {
    name: Option<String>,
}

/// `PUT /scene` (issue 16): an editor uploads a GLB (`Authorization: Bearer TOKEN`, at most
/// `max_scene_bytes`) and the server serves it from now on: its engine is built here, off
/// the engine thread, so a scene that does not load or lay out changes nothing; then the
/// gate starts the journal over from it (origin `upload:NAME`, the GLB kept beside it) and
/// the engine thread takes it. Subscribers get the new pages and every tile.
async fn put_scene(
    State(app): State<Arc<App>>,
    axum::extract::Query(query): axum::extract::Query<SceneQuery>,
    headers: axum::http::HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Response {
    let token = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    if !token.is_some_and(|t| super::connection::same_token(t, &app.token)) {
        return error(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "uploading a scene needs the server's bearer token (Authorization: Bearer TOKEN)"
                .into(),
        );
    }
    let body = match body {
        Ok(b) => b,
        Err(e) => {
            let too_large = e.status() == StatusCode::PAYLOAD_TOO_LARGE;
            return error(
                e.status(),
                if too_large {
                    "limit_exceeded"
                } else {
                    "bad_scene"
                },
                if too_large {
                    format!(
                        "the scene is larger than this server's limit of {} bytes (--max-scene-bytes)",
                        app.limits.max_scene_bytes
                    )
                } else {
                    format!("the request body: {}", e.body_text())
                },
            );
        }
    };
    let name = query.name.unwrap_or_else(|| "scene.glb".into());
    if name.is_empty()
        || name.len() > 128
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "._- ".contains(c))
    {
        return error(
            StatusCode::BAD_REQUEST,
            "bad_field",
            "name: 1 to 128 letters, digits, spaces, '.', '_' or '-'".into(),
        );
    }
    if !body.starts_with(b"glTF") {
        return error(
            StatusCode::BAD_REQUEST,
            "bad_scene",
            "the body is not a GLB (binary glTF, starting with 'glTF'); a .gltf with files beside it cannot be uploaded".into(),
        );
    }
    let (settings, backend) = app.bake.clone();
    let glb = body.to_vec();
    let built = tokio::task::spawn_blocking(move || {
        let imported = crate::scene::gltf_import::load_slice(&glb, None)
            .map_err(|e| ("bad_scene", format!("the scene does not load: {e}")))?;
        let engine = crate::engine::Engine::new(imported.scene, settings, backend)
            .map_err(|e| ("bad_scene", format!("the scene cannot be baked: {e}")))?;
        Ok::<_, (&str, String)>((engine, imported.warnings, glb))
    })
    .await;
    let (engine, warnings, glb) = match built {
        Ok(Ok(b)) => b,
        Ok(Err((code, message))) => return error(StatusCode::BAD_REQUEST, code, message),
        Err(e) => {
            return error(
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                format!("building the scene's engine failed: {e}"),
            )
        }
    };
    let (objects, lights) = {
        let s = engine.scene().current();
        (s.objects.len(), s.lights.len())
    };
    let pages: Vec<_> = engine
        .atlas()
        .pages
        .iter()
        .map(|p| json!({"width": p.width, "height": p.height}))
        .collect();
    let (served, is_served) = tokio::sync::oneshot::channel();
    let upload = super::gate::Upload {
        engine,
        glb,
        origin_name: format!("{}{name}", crate::journal::UPLOAD_PREFIX),
        served,
    };
    let accepted = app
        .edit(super::gate::EditBatch::Load(Box::new(upload)), "scene")
        .await;
    // Answered once the scene is the published one: a `scene` request or `/scene.glb`
    // after the reply sees it.
    if matches!(accepted, Ok(Ok(_))) {
        let _ = is_served.await;
    }
    // The publication that first holds the new scene: states before it are the old one's.
    let seq = app.shared.published.read().unwrap().seq;
    match accepted {
        Ok(Ok(a)) => (
            [(header::CONTENT_TYPE, "application/json")],
            json!({"epoch": a.epoch, "seq": seq, "objects": objects, "lights": lights,
                "pages": pages, "warnings": warnings})
            .to_string(),
        )
            .into_response(),
        Ok(Err(e)) => error(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            e.message.clone(),
        ),
        Err(_) => error(
            StatusCode::SERVICE_UNAVAILABLE,
            "internal",
            "the server is stopping".into(),
        ),
    }
}

async fn not_found(uri: axum::http::Uri) -> Response {
    error(
        StatusCode::NOT_FOUND,
        "not_found",
        format!("no route {}; see proto/README.md", uri.path()),
    )
}

async fn method_not_allowed(method: axum::http::Method, uri: axum::http::Uri) -> Response {
    error(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!("{} does not take {method}", uri.path()),
    )
}

async fn viewer() -> Response {
    serve_viewer_file("index.html")
}

async fn viewer_file(Path(file): Path<String>) -> Response {
    serve_viewer_file(&file)
}

/// An embedded viewer file. `no-cache`: a browser revalidates, so a restarted server with a
/// new viewer is never mixed with cached scripts of the old one.
fn serve_viewer_file(path: &str) -> Response {
    match super::viewer_files::find(path) {
        Some(f) => (
            [
                (header::CONTENT_TYPE, f.mime),
                (header::CACHE_CONTROL, "no-cache"),
            ],
            f.bytes,
        )
            .into_response(),
        None => error(
            StatusCode::NOT_FOUND,
            "not_found",
            format!("no viewer file {path:?}"),
        ),
    }
}

async fn websocket(
    ws: WebSocketUpgrade,
    headers: axum::http::HeaderMap,
    State(app): State<Arc<App>>,
) -> Response {
    // The transport holds a whole message before anyone reads it: only a client that shows
    // the editors' token on the upgrade may send large ones.
    let with_token = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .is_some_and(|t| super::connection::same_token(t.trim(), &app.token));
    let max = if with_token {
        app.limits.max_message_bytes
    } else {
        app.limits
            .max_message_bytes_without_token
            .min(app.limits.max_message_bytes)
    };
    ws.max_message_size(max)
        .max_frame_size(max)
        .on_upgrade(move |socket| super::connection::serve(socket, app))
}

fn error(status: StatusCode, code: &str, message: String) -> Response {
    (
        status,
        [(header::CONTENT_TYPE, "application/json")],
        json!({"code": code, "message": message}).to_string(),
    )
        .into_response()
}

async fn healthz(State(app): State<Arc<App>>) -> Response {
    let p = app.shared.published.read().unwrap();
    let reasons = app.shared.health.reasons();
    let body = json!({
        "status": if reasons.is_empty() { "ok" } else { "failing" },
        "reasons": reasons,
        "paused": app.shared.paused.load(Relaxed),
        "seq": p.seq,
        "epoch": p.epoch,
        "converged": app.shared.settled(&p),
        "accepted_epoch": app.shared.accepted_epoch.load(Relaxed),
        "journal_length": app.shared.journal_length.load(Relaxed),
        "pages": p.pages.len(),
        "subscribers": app.shared.metrics.subscribers.load(Relaxed),
    });
    let status = if reasons.is_empty() {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (
        status,
        [(header::CONTENT_TYPE, "application/json")],
        body.to_string(),
    )
        .into_response()
}

async fn metrics(State(app): State<Arc<App>>) -> impl IntoResponse {
    let settled = app.shared.settled(&app.shared.published.read().unwrap());
    app.shared.metrics.converged.store(settled as u64, Relaxed);
    let mut text = app.shared.metrics.render();
    let healthy = app.shared.health.reasons().is_empty() as u8;
    use std::fmt::Write;
    let _ = writeln!(
        text,
        "# HELP kiln_healthy 1 unless /healthz answers 503 (engine failed, journal refusing).\n# TYPE kiln_healthy gauge\nkiln_healthy {healthy}"
    );
    super::metrics::render_process(&mut text, app.started);
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text)
}

/// `GET /lightmap/{page}.exr`: one page as float RGB EXR (lux), the published state; the
/// `X-Kiln-Seq` header says which.
async fn lightmap_page(State(app): State<Arc<App>>, Path(file): Path<String>) -> Response {
    let Some(page) = file
        .strip_suffix(".exr")
        .and_then(|p| p.parse::<usize>().ok())
    else {
        return error(
            StatusCode::NOT_FOUND,
            "not_found",
            format!("`{file}`: pages are /lightmap/N.exr"),
        );
    };
    let (seq, width, height, values) = {
        let p = app.shared.published.read().unwrap();
        let Some(pg) = p.pages.get(page) else {
            return error(
                StatusCode::NOT_FOUND,
                "not_found",
                format!("no page {page}; the lightmap has {}", p.pages.len()),
            );
        };
        (p.seq, pg.width, pg.height, pg.assemble())
    };
    file_response("image/x-exr", seq, move || {
        crate::lightmap::export::exr_bytes(width, height, &values).map_err(|e| e.to_string())
    })
    .await
}

/// Encodes a file off the async threads and serves it with the publication it shows.
async fn file_response(
    content_type: &'static str,
    seq: u64,
    encode: impl FnOnce() -> Result<Vec<u8>, String> + Send + 'static,
) -> Response {
    match tokio::task::spawn_blocking(encode).await {
        Ok(Ok(b)) => (
            [
                (header::CONTENT_TYPE, content_type.to_string()),
                (
                    header::HeaderName::from_static("x-kiln-seq"),
                    seq.to_string(),
                ),
            ],
            b,
        )
            .into_response(),
        Ok(Err(e)) => error(StatusCode::INTERNAL_SERVER_ERROR, "internal", e),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, "internal", e.to_string()),
    }
}

/// `GET /scene.glb`: the current scene with the published lightmap (`MOZ_lightmap`).
async fn scene_glb(State(app): State<Arc<App>>) -> Response {
    let (seq, state, atlas, views) = {
        let p = app.shared.published.read().unwrap();
        let views: Vec<_> = p.pages.iter().map(|pg| pg.assemble()).collect();
        (p.seq, p.scene.clone(), p.atlas.clone(), views)
    };
    file_response("model/gltf-binary", seq, move || {
        crate::lightmap::glb::to_glb_with_views(&state, &atlas, &views).map_err(|e| e.to_string())
    })
    .await
}

/// `GET /lightmap/uvs.json` (issue 16): where every lightmapped object's triangles lie in
/// the atlas, for a client that shows the lightmap on its own copy of the meshes (the
/// Blender add-on). Per object: its triangles' corner positions in object space (as the
/// server holds the mesh, 9 numbers each), their corner UVs in page texels (x right, y down
/// from the page's top row, 6 each) and each triangle's page. With the publication `seq` and
/// the pages' sizes.
async fn lightmap_uvs(State(app): State<Arc<App>>) -> Response {
    let (seq, state, atlas) = {
        let p = app.shared.published.read().unwrap();
        (p.seq, p.scene.clone(), p.atlas.clone())
    };
    let body = tokio::task::spawn_blocking(move || {
        let mut charts_of: std::collections::BTreeMap<_, Vec<_>> = Default::default();
        for c in &atlas.charts {
            charts_of.entry(c.object).or_default().push(c);
        }
        let mut objects = Vec::new();
        for (id, uvs) in &atlas.corner_uvs {
            let Some(object) = state.objects.get(id) else {
                continue;
            };
            let Some(mesh) = state.meshes.get(&object.mesh) else {
                continue;
            };
            let mut pages = vec![0u32; uvs.len()];
            for c in charts_of.get(id).into_iter().flatten() {
                for &t in &c.triangles {
                    pages[t as usize] = c.page;
                }
            }
            let positions: Vec<f32> = (0..mesh.triangles.len())
                .flat_map(|t| mesh.triangle_positions(t))
                .flat_map(|p| p.to_array())
                .collect();
            let flat: Vec<f32> = uvs.iter().flatten().flat_map(|q| q.to_array()).collect();
            objects.push(
                json!({"id": id.0, "name": object.name, "positions": positions,
                "uvs": flat, "pages": pages}),
            );
        }
        let pages: Vec<_> = atlas
            .pages
            .iter()
            .map(|p| json!({"width": p.width, "height": p.height}))
            .collect();
        json!({"seq": seq, "pages": pages, "objects": objects}).to_string()
    })
    .await
    .unwrap_or_default();
    (
        [
            (header::CONTENT_TYPE, "application/json".to_string()),
            (
                header::HeaderName::from_static("x-kiln-seq"),
                seq.to_string(),
            ),
        ],
        body,
    )
        .into_response()
}

/// A `POST /probe` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeBody {
    pub points: Vec<ProbePoint>,
    #[serde(default)]
    pub source: ProbeSource,
}

/// Why a request was refused: its status, code and message (the JSON error body).
#[derive(Debug)]
pub struct HttpError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
}

impl IntoResponse for HttpError {
    fn into_response(self) -> Response {
        error(self.status, self.code, self.message)
    }
}

/// Parses and checks a `POST /probe` body: JSON of the right shape (`bad_json` apart from
/// `bad_field`, the field named), at most `max_points` points (`limit_exceeded`), finite
/// coordinates and non-zero normals (`bad_field`).
pub fn parse_probe_body(body: &[u8], max_points: usize) -> Result<ProbeBody, HttpError> {
    let bad = |status, code, message| HttpError {
        status,
        code,
        message,
    };
    let parsed: Result<ProbeBody, _> =
        serde_path_to_error::deserialize(&mut serde_json::Deserializer::from_slice(body));
    let body = parsed.map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        // Text that is not JSON is bad_json; JSON of the wrong shape names its field.
        let code = match inner.classify() {
            serde_json::error::Category::Data => "bad_field",
            _ => "bad_json",
        };
        bad(StatusCode::BAD_REQUEST, code, format!("{path}: {inner}"))
    })?;
    if body.points.len() > max_points {
        return Err(bad(
            StatusCode::PAYLOAD_TOO_LARGE,
            "limit_exceeded",
            format!(
                "{} points; at most {max_points} per probe",
                body.points.len()
            ),
        ));
    }
    for (i, p) in body.points.iter().enumerate() {
        if p.position.iter().chain(&p.normal).any(|x| !x.is_finite())
            || glam::Vec3::from(p.normal).length_squared() < 1e-12
        {
            return Err(bad(
                StatusCode::BAD_REQUEST,
                "bad_field",
                format!("points[{i}]: coordinates must be finite and the normal non-zero"),
            ));
        }
    }
    Ok(body)
}

/// `POST /probe` with `{"points": [{"position": [..], "normal": [..]}], "source": "lights"}`.
async fn probe(
    State(app): State<Arc<App>>,
    axum::extract::ConnectInfo(peer): axum::extract::ConnectInfo<std::net::SocketAddr>,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Response {
    let body = match body {
        Ok(b) => b,
        Err(e) => {
            return error(
                e.status(),
                if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                    "limit_exceeded"
                } else {
                    "bad_json"
                },
                format!("the request body: {}", e.body_text()),
            )
        }
    };
    let rate = app.limits.max_probe_points;
    let body = match parse_probe_body(&body, rate) {
        Ok(b) => b,
        Err(e) => return e.into_response(),
    };
    if !app.probe_rates.take(peer.ip(), body.points.len(), rate) {
        return error(
            StatusCode::TOO_MANY_REQUESTS,
            "rate_limited",
            format!(
                "more than {rate} probe points a second from {}; try again shortly",
                peer.ip()
            ),
        );
    }
    // Dropped with the request when the client goes: the evaluation stops.
    match app.probe(&body.points, body.source).await {
        Ok(a) => (
            [(header::CONTENT_TYPE, "application/json")],
            json!({"seq": a.seq, "epoch": a.epoch, "lux": a.lux, "reasons": a.reasons}).to_string(),
        )
            .into_response(),
        Err(e) => error(
            StatusCode::SERVICE_UNAVAILABLE,
            if e.code == super::protocol::ErrorCode::Busy {
                "busy"
            } else {
                "internal"
            },
            e.message,
        ),
    }
}
