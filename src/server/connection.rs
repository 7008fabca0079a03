//! One websocket connection: the handshake and role, rate limit, requests forwarded to the
//! engine thread, and the subscription pump.
//!
//! A subscriber is sent the tiles whose publication number is above the last state it got,
//! read from the published state at the moment of sending: a slow subscriber skips the
//! states in between (coalescing, latest version of each tile) and holds at most one copy of
//! its tiles, so it never slows the engine or anyone else.
//!
//! One concept: one websocket's life (handshake, roles, rate limit, pipelined requests,
//! subscription pump), whose parts share the connection's state.

use super::frame::{self, FrameHeader, FLAG_SNAPSHOT};
use super::gate::EditBatch;
use super::protocol::{
    decode_client, ClientMessage, Encoding, ErrorCode, EstimateMsg, MsgId, PageInfo, ProtocolError,
    Region, Role, ServerMessage, SubscribeMsg, TileEstimate, PROTOCOL_VERSIONS,
};
use super::worker::Command;
use super::App;
use crate::lightmap::TILE_SIZE;
use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures_util::{SinkExt, StreamExt};
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::{mpsc, oneshot};

/// A subscription's choice of tiles and encoding, and the last state it was sent.
struct Subscription {
    pages: Vec<u32>,
    region: Option<Region>,
    encoding: Encoding,
    tile_estimates: bool,
    /// Frames are packed into binary messages of up to this many bytes (0: one each).
    batch_bytes: usize,
    /// Subscribed to every page, those added later too.
    all_pages: bool,
    /// The publication the subscriber's tiles are at; `None` before the snapshot.
    at: Option<u64>,
}

impl Subscription {
    fn wants(&self, page: u32, rect: (u32, u32, u32, u32)) -> bool {
        if !self.pages.contains(&page) {
            return false;
        }
        match self.region {
            None => true,
            Some(r) => {
                let (x, y, w, h) = rect;
                x < r.x.saturating_add(r.width)
                    && r.x < x + w
                    && y < r.y.saturating_add(r.height)
                    && r.y < y + h
            }
        }
    }
}

/// What the reader half hands the session.
enum Inbound {
    Text(Vec<u8>),
    /// A text message over the rate limit: answered with `rate_limited`, not processed.
    Limited(Vec<u8>),
    Binary,
    /// The transport failed (e.g. a message over the size limit); the reason for the close.
    Broken(String),
}

/// Token bucket: `rate` messages a second, bursts of twice that.
struct RateLimit {
    rate: f64,
    tokens: f64,
    last: Instant,
}

impl RateLimit {
    fn new(rate: u32) -> RateLimit {
        RateLimit {
            rate: rate as f64,
            tokens: 2.0 * rate as f64,
            last: Instant::now(),
        }
    }

    fn take(&mut self) -> bool {
        let now = Instant::now();
        self.tokens = (self.tokens + now.duration_since(self.last).as_secs_f64() * self.rate)
            .min(2.0 * self.rate);
        self.last = now;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// Compares tokens in time independent of where they differ.
pub fn same_token(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

type Sink = futures_util::stream::SplitSink<WebSocket, Message>;

/// A reply the engine thread will give; `None` when the engine has stopped.
type PendingReply =
    std::pin::Pin<Box<dyn std::future::Future<Output = Option<ServerMessage>> + Send>>;

/// Requests a connection may have in flight at the engine thread before it stops reading:
/// edits are pipelined (an editor sending 100 edits a second is not held to one per engine
/// step), and the queue is bounded.
const MAX_IN_FLIGHT: usize = 256;

struct Session {
    app: Arc<App>,
    sink: Sink,
    role: Option<Role>,
    subscription: Option<Subscription>,
    /// The page layout the client was told of (in `welcome`, then `pages`).
    layout_told: u64,
    /// Replies still to come from the engine thread, sent in request order.
    pending: futures_util::stream::FuturesOrdered<PendingReply>,
    /// Probes of this connection not answered yet.
    probes_in_flight: Arc<std::sync::atomic::AtomicUsize>,
}

/// Probes one connection may have in flight (the server's whole queue is
/// [`super::probes::MAX_QUEUED`]).
const MAX_PROBES_IN_FLIGHT: usize = 4;

/// Every published page's size and tiles, as `welcome` and `pages` tell them.
fn page_infos(p: &super::published::Published) -> Vec<PageInfo> {
    p.pages
        .iter()
        .map(|pg| PageInfo {
            width: pg.width,
            height: pg.height,
            tiles_x: pg.tiles_x,
            tiles_y: pg.tiles_y,
        })
        .collect()
}

/// Serves one websocket until the client goes or the transport fails.
pub async fn serve(socket: WebSocket, app: Arc<App>) {
    app.shared.metrics.connections.fetch_add(1, Relaxed);
    let (sink, mut stream) = socket.split();
    let (tx, mut inbox) = mpsc::channel::<Inbound>(64);
    let rate = app.limits.messages_per_second;
    let reader = tokio::spawn(async move {
        let mut limit = RateLimit::new(rate);
        while let Some(m) = stream.next().await {
            let inbound = match m {
                Ok(Message::Text(t)) => {
                    let bytes = t.as_str().as_bytes().to_vec();
                    if limit.take() {
                        Inbound::Text(bytes)
                    } else {
                        Inbound::Limited(bytes)
                    }
                }
                Ok(Message::Binary(_)) => Inbound::Binary,
                Ok(Message::Close(_)) => break,
                Ok(_) => continue,
                Err(e) => {
                    let _ = tx.send(Inbound::Broken(e.to_string())).await;
                    break;
                }
            };
            if tx.send(inbound).await.is_err() {
                break;
            }
        }
    });
    let mut seq_rx = app.shared.seq.subscribe();
    let limits = app.connections;
    let opened = tokio::time::Instant::now();
    let mut last_inbound = opened;
    let mut session = Session {
        app: app.clone(),
        sink,
        role: None,
        subscription: None,
        layout_told: 0,
        pending: futures_util::stream::FuturesOrdered::new(),
        probes_in_flight: Arc::default(),
    };
    loop {
        let subscribed = session.subscription.is_some();
        let waiting = !session.pending.is_empty();
        let room = session.pending.len() < MAX_IN_FLIGHT;
        let greeted = session.role.is_some();
        // Closed when it never says hello, or sits with nothing to send or receive.
        let deadline = if greeted {
            last_inbound + limits.idle_timeout
        } else {
            opened + limits.hello_timeout
        };
        let idle = !subscribed && !waiting;
        tokio::select! {
            _ = tokio::time::sleep_until(deadline), if idle || !greeted => {
                let frame = timeout_close(greeted, &limits);
                let close = session.sink.send(Message::Close(Some(frame)));
                let _ = tokio::time::timeout(limits.send_timeout, close).await;
                break;
            }
            Some(reply) = session.pending.next(), if waiting => {
                let Some(reply) = reply else { break };
                if session.send(reply).await.is_err() {
                    break;
                }
            }
            m = inbox.recv(), if room => {
                let Some(m) = m else { break };
                last_inbound = tokio::time::Instant::now();
                if !session.inbound(m).await {
                    break;
                }
            }
            changed = seq_rx.changed(), if subscribed => {
                if changed.is_err() {
                    break;
                }
                seq_rx.borrow_and_update();
                if session.pump(false).await.is_err() {
                    break;
                }
            }
        }
    }
    if session.subscription.is_some() {
        app.shared.metrics.subscribers.fetch_sub(1, Relaxed);
    }
    reader.abort();
}

/// The close frame of a connection that timed out: no hello (policy) or idle (normal).
fn timeout_close(greeted: bool, limits: &super::ConnectionLimits) -> CloseFrame {
    if greeted {
        CloseFrame {
            code: 1000,
            reason: format!("idle for {} s", limits.idle_timeout.as_secs()).into(),
        }
    } else {
        CloseFrame {
            code: 1008,
            reason: format!("no hello within {} s", limits.hello_timeout.as_secs()).into(),
        }
    }
}

impl Session {
    async fn send(&mut self, m: ServerMessage) -> Result<(), axum::Error> {
        if matches!(m, ServerMessage::Error { .. }) {
            self.app.shared.metrics.error_replies.fetch_add(1, Relaxed);
        }
        // A client that does not take its replies is disconnected, as a subscriber that
        // does not take its frames is.
        match tokio::time::timeout(
            self.app.connections.send_timeout,
            self.sink.send(Message::Text(m.to_json().into())),
        )
        .await
        {
            Ok(sent) => sent,
            Err(_) => Err(axum::Error::new("the client stopped reading")),
        }
    }

    async fn reply_error(&mut self, id: Option<MsgId>, e: ProtocolError) -> bool {
        self.send(ServerMessage::error(id, e)).await.is_ok()
    }

    /// Handles one inbound event; false ends the session.
    async fn inbound(&mut self, m: Inbound) -> bool {
        let metrics = &self.app.shared.metrics;
        metrics.messages.fetch_add(1, Relaxed);
        match m {
            Inbound::Text(bytes) if self.role.is_none() && !super::protocol::is_hello(&bytes) => {
                // Before the handshake only a hello is decoded.
                let id = super::protocol::message_id(&bytes);
                self.reply_error(
                    id,
                    ProtocolError::new(ErrorCode::HelloRequired, "send `hello` first"),
                )
                .await
            }
            Inbound::Text(bytes) => match decode_client(&bytes) {
                Ok(msg) => self.handle(msg).await,
                Err((id, e)) => self.reply_error(id, e).await,
            },
            Inbound::Limited(bytes) => {
                metrics.rate_limited.fetch_add(1, Relaxed);
                // Not decoded: only a small message's id is looked for, to answer it.
                let id = super::protocol::message_id(&bytes);
                let rate = self.app.limits.messages_per_second;
                self.reply_error(
                    id,
                    ProtocolError::new(
                        ErrorCode::RateLimited,
                        format!("more than {rate} messages a second; this one was dropped"),
                    ),
                )
                .await
            }
            Inbound::Binary => {
                self.reply_error(
                    None,
                    ProtocolError::new(
                        ErrorCode::BinaryNotAccepted,
                        "clients send JSON text frames only",
                    ),
                )
                .await
            }
            Inbound::Broken(why) => {
                let too_big = why.contains("too long") || why.contains("too big");
                let frame = CloseFrame {
                    code: if too_big { 1009 } else { 1002 },
                    reason: why.chars().take(120).collect::<String>().into(),
                };
                let _ = self.sink.send(Message::Close(Some(frame))).await;
                false
            }
        }
    }

    async fn handle(&mut self, msg: ClientMessage) -> bool {
        let id = msg.id().cloned();
        if let ClientMessage::Hello(h) = &msg {
            return self.hello(h).await;
        }
        let Some(role) = self.role else {
            return self
                .reply_error(
                    id,
                    ProtocolError::new(ErrorCode::HelloRequired, "send `hello` first"),
                )
                .await;
        };
        if msg.needs_editor() && role != Role::Editor {
            return self
                .reply_error(
                    id,
                    ProtocolError::new(
                        ErrorCode::Forbidden,
                        "viewers are read-only; say hello as an editor with the token",
                    ),
                )
                .await;
        }
        match msg {
            ClientMessage::Hello(_) => unreachable!("handled above"),
            ClientMessage::Edit(m) => {
                self.edits(id, EditBatch::Edits(vec![m.edit]), "edit");
                true
            }
            ClientMessage::Edits(m) => {
                self.edits(id, EditBatch::Edits(m.edits), "edits");
                true
            }
            ClientMessage::SetProfile(m) => {
                // The file is read here; the edit is built by the gate on the accepted
                // scene, in order with every other edit.
                let dir = self.app.assets.clone();
                let name = m.asset.clone();
                let light = m.light;
                let table = tokio::task::spawn_blocking(move || {
                    super::assets::load_profile(dir.as_deref(), &name)
                })
                .await;
                match table {
                    Ok(Ok(table)) => {
                        self.edits(id, EditBatch::Profile { light, table }, "edit");
                        true
                    }
                    Ok(Err(e)) => self.reply_error(id, e).await,
                    Err(e) => {
                        self.reply_error(id, ProtocolError::new(ErrorCode::Internal, e.to_string()))
                            .await
                    }
                }
            }
            ClientMessage::Settings(s) => {
                let (reply, rx) = oneshot::channel();
                self.app.command(Command::Pacing {
                    paused: s.paused,
                    step_paths: s.step_paths,
                    step_updates: s.step_updates,
                    seamless: s.seamless,
                    reply,
                });
                self.pending.push_back(Box::pin(async move {
                    let p = rx.await.ok()?;
                    Some(ServerMessage::Settings {
                        id,
                        paused: p.paused,
                        step_paths: p.step_paths,
                        step_updates: p.step_updates,
                        seamless: p.seamless,
                    })
                }));
                true
            }
            ClientMessage::Subscribe(s) => self.subscribe(id, s).await,
            ClientMessage::Unsubscribe(_) => {
                if self.subscription.take().is_some() {
                    self.app.shared.metrics.subscribers.fetch_sub(1, Relaxed);
                    self.send(ServerMessage::Unsubscribed { id }).await.is_ok()
                } else {
                    self.reply_error(
                        id,
                        ProtocolError::new(ErrorCode::NotSubscribed, "no subscription"),
                    )
                    .await
                }
            }
            ClientMessage::Resync(_) => {
                if self.subscription.is_some() {
                    self.pump(true).await.is_ok()
                } else {
                    self.reply_error(
                        id,
                        ProtocolError::new(ErrorCode::NotSubscribed, "subscribe first"),
                    )
                    .await
                }
            }
            ClientMessage::Probe(p) => {
                let max = self.app.limits.max_probe_points;
                if p.points.len() > max {
                    return self
                        .reply_error(
                            id,
                            ProtocolError::field(
                                ErrorCode::LimitExceeded,
                                "points",
                                format!("{} points; at most {max} per probe", p.points.len()),
                            ),
                        )
                        .await;
                }
                if self.probes_in_flight.load(Relaxed) >= MAX_PROBES_IN_FLIGHT {
                    return self
                        .reply_error(
                            id,
                            ProtocolError::new(
                                ErrorCode::Busy,
                                format!(
                                    "{MAX_PROBES_IN_FLIGHT} probes of this connection are in flight; wait for one"
                                ),
                            ),
                        )
                        .await;
                }
                self.probes_in_flight.fetch_add(1, Relaxed);
                let in_flight = self.probes_in_flight.clone();
                let app = self.app.clone();
                self.pending.push_back(Box::pin(async move {
                    let answer = app.probe(&p.points, p.source).await;
                    in_flight.fetch_sub(1, Relaxed);
                    Some(match answer {
                        Ok(a) => ServerMessage::ProbeResult {
                            id,
                            seq: a.seq,
                            epoch: a.epoch,
                            lux: a.lux,
                            reasons: a.reasons,
                        },
                        Err(e) => ServerMessage::error(id, e),
                    })
                }));
                true
            }
            ClientMessage::Scene(_) => {
                let state = self.app.shared.published.read().unwrap().scene.clone();
                self.send(ServerMessage::scene(id, &state)).await.is_ok()
            }
            ClientMessage::Ping(_) => {
                let (seq, epoch) = {
                    let p = self.app.shared.published.read().unwrap();
                    (p.seq, p.epoch)
                };
                self.send(ServerMessage::Pong { id, seq, epoch })
                    .await
                    .is_ok()
            }
        }
    }

    async fn hello(&mut self, h: &super::protocol::Hello) -> bool {
        let id = h.id.clone();
        let Some(version) = h
            .protocol
            .iter()
            .copied()
            .filter(|v| PROTOCOL_VERSIONS.contains(v))
            .max()
        else {
            return self
                .reply_error(
                    id,
                    ProtocolError::field(
                        ErrorCode::UnsupportedProtocol,
                        "protocol",
                        format!("this server speaks protocol {PROTOCOL_VERSIONS:?}"),
                    ),
                )
                .await;
        };
        if h.role == Role::Editor {
            let ok = h
                .token
                .as_deref()
                .is_some_and(|t| same_token(t, &self.app.token));
            if !ok {
                return self
                    .reply_error(
                        id,
                        ProtocolError::field(
                            ErrorCode::Unauthorized,
                            "token",
                            "the editor role needs the server's bearer token",
                        ),
                    )
                    .await;
            }
        }
        self.role = Some(h.role);
        let welcome = {
            let p = self.app.shared.published.read().unwrap();
            self.layout_told = p.layout;
            ServerMessage::Welcome {
                id,
                protocol: version,
                role: h.role,
                server: format!("kiln {}", env!("CARGO_PKG_VERSION")),
                epoch: p.epoch,
                seq: p.seq,
                tile_size: TILE_SIZE,
                pages: page_infos(&p),
                limits: self.app.limits,
            }
        };
        self.send(welcome).await.is_ok()
    }

    /// Queues an edit batch at the engine thread; its ack or error follows in order.
    fn edits(&mut self, id: Option<MsgId>, batch: EditBatch, field: &'static str) {
        let rx = self.app.edit(batch, field);
        self.pending.push_back(Box::pin(async move {
            Some(match rx.await.ok()? {
                Ok(a) => ServerMessage::Ack {
                    id,
                    epoch: a.epoch,
                    journal_length: a.journal_length,
                    created: a.created,
                },
                Err(e) => ServerMessage::error(id, e),
            })
        }));
    }

    async fn subscribe(&mut self, id: Option<MsgId>, s: SubscribeMsg) -> bool {
        let page_count = self.app.shared.published.read().unwrap().pages.len() as u32;
        let all_pages = s.pages.is_none();
        let pages = match s.pages {
            None => (0..page_count).collect(),
            Some(p) => {
                if let Some(i) = p.iter().position(|&x| x >= page_count) {
                    return self
                        .reply_error(
                            id,
                            ProtocolError::field(
                                ErrorCode::BadField,
                                format!("pages[{i}]"),
                                format!("no page {}; the lightmap has {page_count}", p[i]),
                            ),
                        )
                        .await;
                }
                let mut p = p;
                p.sort_unstable();
                p.dedup();
                p
            }
        };
        if s.batch_bytes > super::protocol::MAX_BATCH_BYTES {
            return self
                .reply_error(
                    id,
                    ProtocolError::field(
                        ErrorCode::BadField,
                        "batch_bytes".to_string(),
                        format!(
                            "at most {} bytes a message, got {}",
                            super::protocol::MAX_BATCH_BYTES,
                            s.batch_bytes
                        ),
                    ),
                )
                .await;
        }
        if self.subscription.is_none() {
            self.app.shared.metrics.subscribers.fetch_add(1, Relaxed);
        }
        self.subscription = Some(Subscription {
            pages: pages.clone(),
            region: s.region,
            encoding: s.encoding,
            tile_estimates: s.tile_estimates,
            batch_bytes: s.batch_bytes as usize,
            all_pages,
            at: None,
        });
        if self
            .send(ServerMessage::Subscribed {
                id,
                pages,
                encoding: s.encoding,
            })
            .await
            .is_err()
        {
            return false;
        }
        self.pump(true).await.is_ok()
    }

    /// Queues one binary message, or fails when the subscriber stopped reading.
    async fn feed_binary(&mut self, bytes: Vec<u8>) -> Result<(), axum::Error> {
        match tokio::time::timeout(
            self.app.connections.send_timeout,
            self.sink.feed(Message::Binary(bytes.into())),
        )
        .await
        {
            Ok(sent) => sent,
            Err(_) => Err(axum::Error::new("subscriber stopped reading")),
        }
    }

    /// Sends the subscription's tiles changed since its last state (all of them for a
    /// snapshot), then the message that closes the state.
    async fn pump(&mut self, snapshot: bool) -> Result<(), axum::Error> {
        let Some(sub) = &mut self.subscription else {
            return Ok(());
        };
        if snapshot {
            sub.at = None;
        }
        let since = sub.at;
        let (seq, epoch, estimate, tiles, errors, added_pages) = {
            let p = self.app.shared.published.read().unwrap();
            if since == Some(p.seq) {
                return Ok(());
            }
            // Pages the atlas gained, or a new scene's, since the client was told:
            // announced before the frames that fill them. A subscription to every page takes
            // the new ones; one to named pages loses those there are no more.
            let added_pages = (p.layout != self.layout_told).then(|| (p.layout, page_infos(&p)));
            if sub.all_pages {
                sub.pages = (0..p.pages.len() as u32).collect();
            }
            sub.pages.retain(|&page| (page as usize) < p.pages.len());
            let mut tiles = Vec::new();
            let mut errors = Vec::new();
            for &page in &sub.pages {
                let pg = &p.pages[page as usize];
                for ty in 0..pg.tiles_y {
                    for tx in 0..pg.tiles_x {
                        let rect = pg.tile_rect(tx, ty);
                        if !sub.wants(page, rect) {
                            continue;
                        }
                        let i = (ty * pg.tiles_x + tx) as usize;
                        if sub.tile_estimates && pg.tile_error[i] > 0.0 {
                            errors.push(TileEstimate {
                                page,
                                x: tx,
                                y: ty,
                                lux: pg.tile_error[i],
                            });
                        }
                        if since.is_none_or(|s| pg.tile_seq[i] > s) {
                            tiles.push((page, tx, ty, rect, pg.tiles[i].clone()));
                        }
                    }
                }
            }
            // Converged only once every accepted edit is applied too (as /healthz says).
            let mut estimate = EstimateMsg::from(&p.estimate);
            estimate.converged = self.app.shared.settled(&p);
            (p.seq, p.epoch, estimate, tiles, errors, added_pages)
        };
        if let Some((layout, pages)) = added_pages {
            self.layout_told = layout;
            self.send(ServerMessage::Pages { seq, pages }).await?;
        }
        let Some(sub) = &mut self.subscription else {
            return Ok(());
        };
        let encoding = sub.encoding;
        let batch_bytes = sub.batch_bytes;
        let want_errors = sub.tile_estimates;
        sub.at = Some(seq);
        let frames = tiles.len() as u64;
        let app = self.app.clone();
        let metrics = &app.shared.metrics;
        let mut batch = Vec::new();
        for (page, tx, ty, (_, _, w, h), texels) in tiles {
            let header = FrameHeader {
                encoding,
                flags: if since.is_none() { FLAG_SNAPSHOT } else { 0 },
                page,
                tile_x: tx as u16,
                tile_y: ty as u16,
                tile_size: TILE_SIZE as u16,
                width: w as u16,
                height: h as u16,
                seq,
                scale: 1.0,
            };
            let bytes = frame::frame(&header, texels.payload(encoding));
            metrics.frames_sent.fetch_add(1, Relaxed);
            metrics
                .frame_bytes_sent
                .fetch_add(bytes.len() as u64, Relaxed);
            // Batched: frames gather until the next would pass the message size.
            if !batch.is_empty() && batch.len() + bytes.len() > batch_bytes {
                self.feed_binary(std::mem::take(&mut batch)).await?;
            }
            if batch_bytes == 0 {
                self.feed_binary(bytes).await?;
            } else {
                batch.extend_from_slice(&bytes);
            }
        }
        if !batch.is_empty() {
            self.feed_binary(batch).await?;
        }
        let tile_estimates = want_errors.then_some(errors);
        let closing = match since {
            None => ServerMessage::Snapshot {
                seq,
                frames,
                epoch,
                estimate,
                tile_estimates,
            },
            Some(base) => ServerMessage::Update {
                seq,
                base,
                frames,
                epoch,
                estimate,
                tile_estimates,
            },
        };
        self.send(closing).await
    }
}
