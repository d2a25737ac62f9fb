//! A small Foxglove WebSocket server: the shell around `teleop_record::foxglove_ws`. One
//! accept thread, one thread per client (tungstenite over std TCP). Publishing never waits
//! on a client: each has a bounded queue, and what does not fit is dropped and counted.
//!
//! Why not the Foxglove SDK crate: it brings its own tokio WebSocket stack, a second `mcap`
//! version, protobuf and more. This is about 200 lines on tungstenite (BENCHMARKS.md, "Build
//! cost of the operator's optional parts").

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{anyhow, Context, Result};
use teleop_record::foxglove_ws::{self, Channel, Subscriptions, SUBPROTOCOL};
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::{Message, WebSocket};

/// Frames waiting per client before new ones are dropped (at 100 Hz × 8 channels, about 1 s).
const CLIENT_QUEUE: usize = 1024;

/// How long a client thread waits for the client's own messages before it writes again.
const READ_POLL: Duration = Duration::from_millis(5);

#[derive(Debug, Default)]
pub struct ServerStats {
    pub clients_connected: AtomicU64,
    pub frames_sent: AtomicU64,
    /// Frames a slow client's full queue did not take.
    pub frames_dropped: AtomicU64,
    /// Connections that failed (handshake without the Foxglove subprotocol, I/O errors).
    pub client_errors: AtomicU64,
}

struct Client {
    frames: SyncSender<Vec<u8>>,
    subscriptions: Arc<Mutex<Subscriptions>>,
    gone: Arc<AtomicBool>,
}

pub struct LiveServer {
    clients: Arc<Mutex<Vec<Client>>>,
    pub stats: Arc<ServerStats>,
    addr: SocketAddr,
}

impl LiveServer {
    /// Listens on `bind` (`127.0.0.1:8765`) and serves `channels` to every client.
    pub fn start(bind: &str, name: &str, channels: Vec<Channel>) -> Result<LiveServer> {
        let listener = TcpListener::bind(bind).with_context(|| format!("listening on {bind} (--bind)"))?;
        let addr = listener.local_addr()?;
        let clients: Arc<Mutex<Vec<Client>>> = Arc::default();
        let stats = Arc::new(ServerStats::default());
        let (list, st, name) = (clients.clone(), stats.clone(), name.to_string());
        let channels: Arc<[Channel]> = channels.into();
        std::thread::Builder::new().name("foxglove-accept".into()).spawn(move || {
            for stream in listener.incoming() {
                let Ok(stream) = stream else {
                    st.client_errors.fetch_add(1, Ordering::Relaxed);
                    continue;
                };
                let (tx, rx) = mpsc::sync_channel(CLIENT_QUEUE);
                let subscriptions: Arc<Mutex<Subscriptions>> = Arc::default();
                let gone = Arc::new(AtomicBool::new(false));
                if let Ok(mut l) = list.lock() {
                    l.push(Client { frames: tx, subscriptions: subscriptions.clone(), gone: gone.clone() });
                }
                let (channels, name, client_stats) = (channels.clone(), name.clone(), st.clone());
                let spawned = std::thread::Builder::new().name("foxglove-client".into()).spawn(move || {
                    client_stats.clients_connected.fetch_add(1, Ordering::Relaxed);
                    if let Err(e) = serve_client(stream, &name, &channels, &subscriptions, &rx) {
                        client_stats.client_errors.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(error = %e, "a Foxglove client failed");
                    }
                    gone.store(true, Ordering::Relaxed);
                });
                if spawned.is_err() {
                    st.client_errors.fetch_add(1, Ordering::Relaxed);
                }
            }
        })?;
        Ok(LiveServer { clients, stats, addr })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Sends `payload` (JSON) on `channel` to every client subscribed to it.
    pub fn publish(&self, channel: u32, timestamp_ns: u64, payload: &[u8]) {
        let Ok(mut clients) = self.clients.lock() else { return };
        clients.retain(|c| !c.gone.load(Ordering::Relaxed));
        for c in clients.iter() {
            let sub = c.subscriptions.lock().ok().and_then(|s| s.subscription_for(channel));
            let Some(sub) = sub else { continue };
            match c.frames.try_send(foxglove_ws::message_data(sub, timestamp_ns, payload)) {
                Ok(()) => self.stats.frames_sent.fetch_add(1, Ordering::Relaxed),
                Err(TrySendError::Full(_)) => self.stats.frames_dropped.fetch_add(1, Ordering::Relaxed),
                Err(TrySendError::Disconnected(_)) => 0,
            };
        }
    }
}

/// The WebSocket handshake, accepting only clients that offer the Foxglove subprotocol.
fn accept(stream: TcpStream) -> Result<WebSocket<TcpStream>> {
    let choose = |req: &Request, mut resp: Response| -> Result<Response, ErrorResponse> {
        let offered = req.headers().get_all("Sec-WebSocket-Protocol").iter().filter_map(|v| v.to_str().ok());
        if offered.flat_map(|v| v.split(',')).any(|p| p.trim() == SUBPROTOCOL) {
            resp.headers_mut()
                .insert("Sec-WebSocket-Protocol", tungstenite::http::HeaderValue::from_static(SUBPROTOCOL));
            Ok(resp)
        } else {
            let mut e = ErrorResponse::new(Some(format!("this server speaks the {SUBPROTOCOL} subprotocol only")));
            *e.status_mut() = tungstenite::http::StatusCode::BAD_REQUEST;
            Err(e)
        }
    };
    tungstenite::accept_hdr(stream, choose).map_err(|e| anyhow!("WebSocket handshake: {e}"))
}

/// One client: server info and advertise, then its subscriptions in and frames out.
fn serve_client(
    stream: TcpStream,
    name: &str,
    channels: &[Channel],
    subscriptions: &Mutex<Subscriptions>,
    frames: &Receiver<Vec<u8>>,
) -> Result<()> {
    stream.set_nodelay(true)?;
    let mut ws = accept(stream)?;
    ws.get_ref().set_read_timeout(Some(READ_POLL))?;
    let session = format!("{}", teleop_node::clock::unix_time_ns());
    ws.send(Message::text(foxglove_ws::server_info(name, &session)))?;
    ws.send(Message::text(foxglove_ws::advertise(channels)))?;
    loop {
        let mut wrote = false;
        while let Ok(frame) = frames.try_recv() {
            ws.write(Message::binary(frame))?;
            wrote = true;
        }
        if wrote {
            ws.flush()?;
        }
        match ws.read() {
            Ok(Message::Text(text)) => {
                let warnings = match foxglove_ws::parse_client(text.as_str()) {
                    Ok(op) => subscriptions.lock().map(|mut s| s.apply(op, channels)).unwrap_or_default(),
                    Err(e) => vec![e.to_string()],
                };
                for w in warnings {
                    ws.send(Message::text(foxglove_ws::status(1, &w)))?;
                }
            }
            Ok(Message::Close(_)) => return Ok(()),
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => return Ok(()),
            Err(e) => return Err(e.into()),
        }
    }
}
