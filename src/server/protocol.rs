//! The websocket protocol's JSON messages (specified in `proto/`): what clients send, what the
//! server answers, and the strict decoder. Decoding never panics on any input: malformed
//! JSON, a missing or unknown `type`, unknown fields, wrong types and out-of-range values each
//! give a [`ProtocolError`] with a stable code and, where there is one, the field.
//!
//! One concept: the protocol's messages and the strict decoder that names the offending
//! field; every message type is here so the decoder is checked in one place against proto/.

use crate::engine::ErrorEstimate;
use crate::scene::{Edit, LightId};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// Protocol versions this server speaks.
pub const PROTOCOL_VERSIONS: [u32; 1] = [1];

/// A client-chosen message id, echoed in the reply: a string (at most 64 bytes) or an integer.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum MsgId {
    Int(u64),
    Str(String),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// May edit the scene and change settings; needs the bearer token.
    Editor,
    /// Read-only: subscribe and probe.
    Viewer,
}

/// Tile payload encodings (the binary frame's `encoding` byte).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Encoding {
    F32,
    F16,
    Rgbe,
}

/// A rectangle of texels on a page.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Region {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

/// Where probe values come from (as `kiln bake --probe-from`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProbeSource {
    #[default]
    Lights,
    Lightmap,
}

/// A probe point: position and surface normal (world space; the normal need not be unit).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbePoint {
    pub position: [f32; 3],
    pub normal: [f32; 3],
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hello {
    pub id: Option<MsgId>,
    /// Versions the client speaks; the server picks the highest it shares.
    pub protocol: Vec<u32>,
    pub role: Role,
    #[serde(default)]
    pub token: Option<String>,
    /// Free text naming the client, for logs.
    #[serde(default)]
    pub client: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EditMsg {
    pub id: Option<MsgId>,
    pub edit: Edit,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EditsMsg {
    pub id: Option<MsgId>,
    /// Applied as one: all are accepted or none.
    pub edits: Vec<Edit>,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetProfileMsg {
    pub id: Option<MsgId>,
    pub light: LightId,
    /// An IES LM-63 (.ies) or EULUMDAT (.ldt) file in the server's asset directory.
    pub asset: String,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SettingsMsg {
    pub id: Option<MsgId>,
    /// Stop (true) or resume (false) updates; edits are still accepted while paused.
    #[serde(default)]
    pub paused: Option<bool>,
    /// Paths validated per update step (1..=1,048,576).
    #[serde(default)]
    pub step_paths: Option<u32>,
    /// Node updates per step (1..=4096).
    #[serde(default)]
    pub step_updates: Option<u32>,
    /// Keep every whole state between the old and the new lightmap (true, the default), or
    /// apply updates in order of visible error alone (false: sooner, with holes and
    /// doubled light on the way). The converged lightmap is the same.
    #[serde(default)]
    pub seamless: Option<bool>,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubscribeMsg {
    pub id: Option<MsgId>,
    /// Pages to receive (all when absent).
    #[serde(default)]
    pub pages: Option<Vec<u32>>,
    /// Texel rectangle (on every chosen page); tiles meeting it are sent whole.
    #[serde(default)]
    pub region: Option<Region>,
    pub encoding: Encoding,
    /// Also send the per-tile error estimate of every tile in the subscription.
    #[serde(default)]
    pub tile_estimates: bool,
    /// Pack frames back to back into binary messages of up to this many bytes (a frame
    /// larger goes alone); absent or 0: one frame per message. At most
    /// [`MAX_BATCH_BYTES`].
    #[serde(default)]
    pub batch_bytes: u32,
}

/// The largest `batch_bytes` a subscription may ask for.
pub const MAX_BATCH_BYTES: u32 = 16 << 20;

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdOnly {
    pub id: Option<MsgId>,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeMsg {
    pub id: Option<MsgId>,
    pub points: Vec<ProbePoint>,
    #[serde(default)]
    pub source: ProbeSource,
}

/// A decoded client message.
#[derive(Clone, Debug, PartialEq)]
pub enum ClientMessage {
    Hello(Hello),
    Edit(EditMsg),
    Edits(EditsMsg),
    SetProfile(SetProfileMsg),
    Settings(SettingsMsg),
    Subscribe(SubscribeMsg),
    Unsubscribe(IdOnly),
    Resync(IdOnly),
    Probe(ProbeMsg),
    Ping(IdOnly),
    /// Asks for the scene's objects, lights and materials with their ids.
    Scene(IdOnly),
}

/// The `type` values clients may send.
pub const CLIENT_TYPES: [&str; 11] = [
    "hello",
    "edit",
    "edits",
    "set_profile",
    "settings",
    "subscribe",
    "unsubscribe",
    "resync",
    "probe",
    "ping",
    "scene",
];

impl ClientMessage {
    pub fn id(&self) -> Option<&MsgId> {
        match self {
            ClientMessage::Hello(m) => m.id.as_ref(),
            ClientMessage::Edit(m) => m.id.as_ref(),
            ClientMessage::Edits(m) => m.id.as_ref(),
            ClientMessage::SetProfile(m) => m.id.as_ref(),
            ClientMessage::Settings(m) => m.id.as_ref(),
            ClientMessage::Subscribe(m) => m.id.as_ref(),
            ClientMessage::Unsubscribe(m)
            | ClientMessage::Resync(m)
            | ClientMessage::Ping(m)
            | ClientMessage::Scene(m) => m.id.as_ref(),
            ClientMessage::Probe(m) => m.id.as_ref(),
        }
    }

    /// Whether only editors may send it.
    pub fn needs_editor(&self) -> bool {
        matches!(
            self,
            ClientMessage::Edit(_) | ClientMessage::Edits(_) | ClientMessage::SetProfile(_)
        ) || matches!(self, ClientMessage::Settings(s) if s.paused.is_some() || s.step_paths.is_some() || s.step_updates.is_some() || s.seamless.is_some())
    }
}

/// Stable error codes (documented in `proto/README.md`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// Not UTF-8 JSON, or not a JSON object.
    BadJson,
    /// `type` missing or not one the server knows.
    UnknownType,
    /// A field is missing, unknown, of the wrong type or out of range (`field` names it).
    BadField,
    /// A message other than `hello` before the handshake.
    HelloRequired,
    /// No protocol version in common.
    UnsupportedProtocol,
    /// Editor role asked for without the right token.
    Unauthorized,
    /// An editor-only message from a viewer.
    Forbidden,
    /// The edit is not valid for the current scene (`field` names what).
    InvalidEdit,
    /// The edit names an id the scene does not have.
    UnknownId,
    /// A size limit (mesh, batch, probe points) exceeded.
    LimitExceeded,
    /// More messages per second than the connection's limit; the message was dropped.
    RateLimited,
    /// An asset name outside the asset directory, missing, or unreadable.
    BadAsset,
    /// A binary frame from a client (clients send JSON text only).
    BinaryNotAccepted,
    /// Unsubscribe/resync without a subscription.
    NotSubscribed,
    /// The server has too much of this work queued (probes); nothing was done, try again.
    Busy,
    /// The server could not do it (e.g. the journal could not be written); state unchanged.
    Internal,
}

/// An error reply's content.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProtocolError {
    pub code: ErrorCode,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    pub message: String,
}

impl ProtocolError {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> ProtocolError {
        ProtocolError {
            code,
            field: None,
            message: message.into(),
        }
    }

    pub fn field(code: ErrorCode, field: impl Into<String>, message: impl Into<String>) -> Self {
        ProtocolError {
            code,
            field: Some(field.into()),
            message: message.into(),
        }
    }
}

/// Decodes one text frame. The id is returned even when the rest is bad, so the error reply
/// can echo it.
/// Longest string id a message may carry.
pub const MAX_ID_BYTES: usize = 64;

/// The id of a message without decoding the rest: looked for only in messages of at most
/// 4 KiB (what a rate-limited or refused message costs stays small), None otherwise.
pub fn message_id(bytes: &[u8]) -> Option<MsgId> {
    #[derive(Deserialize)]
    struct IdOnly {
        id: Option<MsgId>,
    }
    if bytes.len() > 4096 {
        return None;
    }
    let id = serde_json::from_slice::<IdOnly>(bytes).ok()?.id?;
    match &id {
        MsgId::Str(s) if s.len() > MAX_ID_BYTES => None,
        _ => Some(id),
    }
}

/// Whether a message is a `hello`, read without decoding the rest (before the handshake
/// nothing else is decoded).
pub fn is_hello(bytes: &[u8]) -> bool {
    #[derive(Deserialize)]
    struct Peek<'a> {
        #[serde(rename = "type", borrow)]
        kind: Option<&'a str>,
    }
    serde_json::from_slice::<Peek>(bytes).is_ok_and(|p| p.kind == Some("hello"))
}

pub fn decode_client(bytes: &[u8]) -> Result<ClientMessage, (Option<MsgId>, ProtocolError)> {
    let value: serde_json::Value = serde_json::from_slice(bytes)
        .map_err(|e| (None, ProtocolError::new(ErrorCode::BadJson, e.to_string())))?;
    let Some(obj) = value.as_object() else {
        return Err((
            None,
            ProtocolError::new(ErrorCode::BadJson, "a message is a JSON object"),
        ));
    };
    let id = obj
        .get("id")
        .and_then(|v| serde_json::from_value::<MsgId>(v.clone()).ok());
    if let Some(MsgId::Str(s)) = &id {
        if s.len() > MAX_ID_BYTES {
            // Not echoed: a reply carries ids of at most 64 bytes (server.json).
            return Err((
                None,
                ProtocolError::field(
                    ErrorCode::BadField,
                    "id",
                    format!(
                        "an id is at most {MAX_ID_BYTES} bytes; this one has {}",
                        s.len()
                    ),
                ),
            ));
        }
    }
    let fail = |e: ProtocolError| (id.clone(), e);
    let Some(kind) = obj.get("type") else {
        return Err(fail(ProtocolError::field(
            ErrorCode::UnknownType,
            "type",
            "missing field `type`",
        )));
    };
    let Some(kind) = kind.as_str() else {
        return Err(fail(ProtocolError::field(
            ErrorCode::UnknownType,
            "type",
            "`type` must be a string",
        )));
    };
    let mut body = obj.clone();
    body.remove("type");
    let body = serde_json::Value::Object(body);
    let message = match kind {
        "hello" => ClientMessage::Hello(fields(&body).map_err(fail)?),
        "edit" => ClientMessage::Edit(fields(&body).map_err(fail)?),
        "edits" => ClientMessage::Edits(fields(&body).map_err(fail)?),
        "set_profile" => ClientMessage::SetProfile(fields(&body).map_err(fail)?),
        "settings" => ClientMessage::Settings(fields(&body).map_err(fail)?),
        "subscribe" => ClientMessage::Subscribe(fields(&body).map_err(fail)?),
        "unsubscribe" => ClientMessage::Unsubscribe(fields(&body).map_err(fail)?),
        "resync" => ClientMessage::Resync(fields(&body).map_err(fail)?),
        "probe" => ClientMessage::Probe(fields(&body).map_err(fail)?),
        "ping" => ClientMessage::Ping(fields(&body).map_err(fail)?),
        "scene" => ClientMessage::Scene(fields(&body).map_err(fail)?),
        other => {
            return Err(fail(ProtocolError::field(
                ErrorCode::UnknownType,
                "type",
                format!(
                    "unknown message type `{other}`; expected one of {}",
                    CLIENT_TYPES.join(", ")
                ),
            )))
        }
    };
    check_ranges(&message).map_err(fail)?;
    Ok(message)
}

/// Deserializes a message body, naming the field that is wrong.
fn fields<T: DeserializeOwned>(body: &serde_json::Value) -> Result<T, ProtocolError> {
    serde_path_to_error::deserialize(body).map_err(|e| {
        let mut path = e.path().to_string();
        // serde loses the path inside an internally tagged enum (an `Edit`): find the
        // edit's field that is at fault.
        if let Some(edit) = body.pointer(&json_pointer(&path)) {
            if let Some(key) = faulty_edit_field(edit) {
                path = format!("{path}.{key}");
            }
        }
        let field = if path == "." || path.is_empty() {
            None
        } else {
            Some(path)
        };
        ProtocolError {
            code: ErrorCode::BadField,
            field,
            message: e.into_inner().to_string(),
        }
    })
}

/// The JSON pointer of a serde_path_to_error path (`edits[2]` → `/edits/2`).
fn json_pointer(path: &str) -> String {
    let mut out = String::new();
    for part in path.split('.').filter(|p| !p.is_empty()) {
        let (name, rest) = part.split_once('[').unwrap_or((part, ""));
        out.push('/');
        out.push_str(name);
        for index in rest.split('[') {
            if let Some(i) = index.strip_suffix(']') {
                out.push('/');
                out.push_str(i);
            }
        }
    }
    out
}

/// For an edit object that does not decode: the top-level field whose removal removes the
/// error or turns it into that field's absence — the one at fault. None where no single
/// field is (the tag itself, or nothing to blame).
fn faulty_edit_field(edit: &serde_json::Value) -> Option<String> {
    let object = edit.as_object()?;
    object.get("edit")?.as_str()?;
    if serde_json::from_value::<crate::scene::Edit>(edit.clone()).is_ok() {
        return None;
    }
    object.keys().filter(|k| *k != "edit").find_map(|key| {
        let mut without = object.clone();
        without.remove(key);
        match serde_json::from_value::<crate::scene::Edit>(serde_json::Value::Object(without)) {
            Ok(_) => Some(key.clone()),
            Err(e) if e.to_string().contains(&format!("missing field `{key}`")) => {
                Some(key.clone())
            }
            Err(_) => None,
        }
    })
}

/// Range checks that do not need the scene: non-finite numbers and bounded settings.
fn check_ranges(m: &ClientMessage) -> Result<(), ProtocolError> {
    match m {
        ClientMessage::Settings(s) => {
            if let Some(p) = s.step_paths {
                if !(1..=1 << 20).contains(&p) {
                    return Err(ProtocolError::field(
                        ErrorCode::BadField,
                        "step_paths",
                        format!("{p} is outside 1..=1048576"),
                    ));
                }
            }
            if let Some(u) = s.step_updates {
                if !(1..=4096).contains(&u) {
                    return Err(ProtocolError::field(
                        ErrorCode::BadField,
                        "step_updates",
                        format!("{u} is outside 1..=4096"),
                    ));
                }
            }
        }
        ClientMessage::Probe(p) => {
            for (i, pt) in p.points.iter().enumerate() {
                for (name, v) in [("position", pt.position), ("normal", pt.normal)] {
                    if let Some(c) = v.iter().position(|x| !x.is_finite()) {
                        return Err(ProtocolError::field(
                            ErrorCode::BadField,
                            format!("points[{i}].{name}[{c}]"),
                            "not a finite number",
                        ));
                    }
                }
                if glam::Vec3::from(pt.normal).length_squared() < 1e-12 {
                    return Err(ProtocolError::field(
                        ErrorCode::BadField,
                        format!("points[{i}].normal"),
                        "the normal must not be zero",
                    ));
                }
            }
        }
        ClientMessage::Subscribe(s) => {
            if let Some(r) = s.region {
                if r.width == 0 || r.height == 0 {
                    return Err(ProtocolError::field(
                        ErrorCode::BadField,
                        "region",
                        "a region has a non-zero width and height",
                    ));
                }
            }
        }
        _ => {}
    }
    Ok(())
}

/// One page's shape, as `welcome` describes it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PageInfo {
    pub width: u32,
    pub height: u32,
    pub tiles_x: u32,
    pub tiles_y: u32,
}

/// The error estimate as it travels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EstimateMsg {
    pub invalid_flux_lm: f64,
    pub relative: f64,
    pub rms_lux: f64,
    pub max_tile_lux: f64,
    pub pending_updates: u64,
    pub paths_valid: bool,
    pub converged: bool,
}

impl From<&ErrorEstimate> for EstimateMsg {
    fn from(e: &ErrorEstimate) -> Self {
        EstimateMsg {
            invalid_flux_lm: e.invalid_flux,
            relative: e.relative,
            rms_lux: e.rms_lux,
            max_tile_lux: e.max_tile_lux,
            pending_updates: e.pending_updates as u64,
            paths_valid: e.paths_valid,
            converged: e.converged,
        }
    }
}

/// Ids an accepted edit created.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Created {
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub meshes: Vec<u32>,
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub materials: Vec<u32>,
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub objects: Vec<u32>,
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub lights: Vec<u32>,
}

/// What the server sends as text frames.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    Welcome {
        id: Option<MsgId>,
        protocol: u32,
        role: Role,
        server: String,
        epoch: u64,
        seq: u64,
        tile_size: u32,
        pages: Vec<PageInfo>,
        limits: Limits,
    },
    /// An accepted edit (or batch): journaled, applied; `epoch` is the scene version it made.
    Ack {
        id: Option<MsgId>,
        epoch: u64,
        /// Edits in the journal after this one.
        journal_length: u64,
        created: Created,
    },
    Error {
        id: Option<MsgId>,
        #[serde(flatten)]
        error: ProtocolError,
    },
    Settings {
        id: Option<MsgId>,
        paused: bool,
        step_paths: u32,
        step_updates: u32,
        seamless: bool,
    },
    Subscribed {
        id: Option<MsgId>,
        pages: Vec<u32>,
        encoding: Encoding,
    },
    Unsubscribed {
        id: Option<MsgId>,
    },
    /// Ends a snapshot: every tile of the subscription as of `seq` came in the `frames` binary
    /// frames before it.
    Snapshot {
        seq: u64,
        frames: u64,
        epoch: u64,
        estimate: EstimateMsg,
        #[serde(skip_serializing_if = "Option::is_none", default)]
        tile_estimates: Option<Vec<TileEstimate>>,
    },
    /// The atlas gained pages (an added object's charts found no room): every page, sent
    /// before the frames of state `seq`, the first to fill the new ones.
    Pages {
        seq: u64,
        pages: Vec<PageInfo>,
    },
    /// Ends a delta: the `frames` binary frames before it take the subscriber's tiles from
    /// state `base` (the last snapshot or update it got) to state `seq`.
    Update {
        seq: u64,
        base: u64,
        frames: u64,
        epoch: u64,
        estimate: EstimateMsg,
        #[serde(skip_serializing_if = "Option::is_none", default)]
        tile_estimates: Option<Vec<TileEstimate>>,
    },
    ProbeResult {
        id: Option<MsgId>,
        seq: u64,
        epoch: u64,
        /// Illuminance per point (lx, linear RGB); null where the point has no reading.
        lux: Vec<Option<[f32; 3]>>,
        /// Per point, why its `lux` is null (`inside_geometry`, `back_of_surface`,
        /// `no_surface`), or null.
        reasons: Vec<Option<crate::engine::ProbeRefusal>>,
    },
    Pong {
        id: Option<MsgId>,
        seq: u64,
        epoch: u64,
    },
    /// The scene's contents with their ids, as of `epoch`.
    Scene {
        id: Option<MsgId>,
        epoch: u64,
        objects: Vec<ObjectInfo>,
        lights: Vec<LightInfo>,
        materials: Vec<MaterialInfo>,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectInfo {
    pub id: u32,
    pub name: String,
    pub mesh: u32,
    pub triangles: usize,
    pub materials: Vec<u32>,
    pub transform: crate::scene::Transform,
    pub receives_lightmap: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LightInfo {
    pub id: u32,
    pub light: crate::scene::Light,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MaterialInfo {
    pub id: u32,
    pub material: crate::scene::Material,
}

impl ServerMessage {
    /// The `scene` reply for a scene state.
    pub fn scene(id: Option<MsgId>, state: &crate::scene::SceneState) -> ServerMessage {
        ServerMessage::Scene {
            id,
            epoch: state.epoch.0,
            objects: state
                .objects
                .iter()
                .map(|(k, o)| {
                    ObjectInfo {
                        id: k.0,
                        name: o.name.clone(),
                        mesh: o.mesh.0,
                        triangles: state.meshes.get(&o.mesh).map_or(0, |m| m.triangles.len()),
                        materials: o.materials.iter().map(|m| m.0).collect(),
                        // Exactly as held: sent back as `move_object` it changes nothing.
                        transform: o.placement,
                        receives_lightmap: o.receives_lightmap,
                    }
                })
                .collect(),
            lights: state
                .lights
                .iter()
                .map(|(k, l)| LightInfo {
                    id: k.0,
                    light: (**l).clone(),
                })
                .collect(),
            materials: state
                .materials
                .iter()
                .map(|(k, m)| MaterialInfo {
                    id: k.0,
                    material: (**m).clone(),
                })
                .collect(),
        }
    }
}

/// A tile's estimated error.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TileEstimate {
    pub page: u32,
    pub x: u32,
    pub y: u32,
    pub lux: f32,
}

/// The limits a connection works under, told in `welcome`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Limits {
    /// Largest websocket message of a connection whose upgrade request carried the editors'
    /// token (`Authorization: Bearer TOKEN`).
    pub max_message_bytes: usize,
    /// Largest websocket message of any other connection (and so before any `hello`): the
    /// transport refuses more, so a client without the token cannot make the server hold
    /// a large message.
    pub max_message_bytes_without_token: usize,
    pub messages_per_second: u32,
    pub max_mesh_triangles: usize,
    pub max_batch_edits: usize,
    pub max_probe_points: usize,
    /// Largest GLB `PUT /scene` takes.
    pub max_scene_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message_bytes: 32 << 20,
            max_message_bytes_without_token: 1 << 20,
            messages_per_second: 400,
            max_mesh_triangles: 1_000_000,
            max_batch_edits: 10_000,
            max_probe_points: 65_536,
            max_scene_bytes: 256 << 20,
        }
    }
}

impl ServerMessage {
    pub fn error(id: Option<MsgId>, error: ProtocolError) -> ServerMessage {
        ServerMessage::Error { id, error }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("server messages always serialize")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> ProtocolError {
        decode_client(text.as_bytes()).unwrap_err().1
    }

    #[test]
    fn fields_are_named() {
        let e = err(r#"{"type":"hello","protocol":[1],"role":"admin"}"#);
        assert_eq!(
            (e.code, e.field.as_deref()),
            (ErrorCode::BadField, Some("role"))
        );
        let e = err(r#"{"type":"subscribe","encoding":"f16","pages":[0,"x"]}"#);
        assert_eq!(e.field.as_deref(), Some("pages[1]"));
        let e = err(r#"{"type":"ping","id":3,"colour":1}"#);
        assert!(e.message.contains("colour"), "{e:?}");
        let e = err(r#"{"type":"probe","points":[{"position":[0,0,1e39],"normal":[0,0,1]}]}"#);
        assert_eq!(e.field.as_deref(), Some("points[0].position[2]"));
        assert_eq!(err("[1]").code, ErrorCode::BadJson);
        assert_eq!(err(r#"{"type":"nap"}"#).code, ErrorCode::UnknownType);
        assert_eq!(err(r#"{"type":"ping","x":NaN}"#).code, ErrorCode::BadJson);
    }

    #[test]
    fn the_id_comes_back_with_an_error() {
        let (id, e) =
            decode_client(br#"{"type":"edit","id":"a1","edit":{"edit":"nope"}}"#).unwrap_err();
        assert_eq!(id, Some(MsgId::Str("a1".into())));
        // The unknown kind is named down to the tag field.
        assert_eq!(e.field.as_deref(), Some("edit.edit"));
        assert!(e.message.contains("nope"), "{e:?}");
    }
}
