//! `run --live [ADDR]`: the recording's channels served while the run goes on, over the Foxglove
//! WebSocket protocol (the `foxglove` crate's server).
//!
//! The recorder's writer thread hands each message it writes — topic, schema, log time, JSON body —
//! to the live view through a bounded queue with `try_send`: a full queue drops the message and
//! counts it, so neither the writer nor the control thread ever waits for a viewer. The live
//! view's thread logs them on the server's channels, one per recording channel with the same
//! schema, so a viewer sees what the file gets. The server runs on a one-worker tokio runtime of
//! its own; on the wall clock its threads go to the background core(s) as perception does.

use crate::{schemas, topics};
use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema, WebSocketServer, WebSocketServerHandle};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Messages queued between the recorder and the live view.
pub const LIVE_QUEUE: usize = 4096;
/// Messages the server holds per client before it drops the oldest.
const CLIENT_BACKLOG: usize = 1024;

/// Why the live view did not start.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error("--live {0}: expected HOST:PORT")]
    Address(String),
    #[error("cannot start the live view's runtime: {0}")]
    Runtime(std::io::Error),
    #[error("cannot start the Foxglove WebSocket server on {addr}: {source}")]
    Server { addr: String, source: foxglove::FoxgloveError },
    #[error("cannot start the live view's thread: {0}")]
    Thread(std::io::Error),
}

/// One message for the live view.
pub struct LiveMessage {
    pub topic: String,
    pub schema: &'static str,
    pub log_time: u64,
    pub body: Vec<u8>,
}

/// The recorder's end of the live view's queue.
#[derive(Clone)]
pub struct LiveTap {
    tx: SyncSender<LiveMessage>,
    dropped: Arc<AtomicU64>,
}

impl std::fmt::Debug for LiveTap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveTap").field("dropped", &self.dropped.load(Ordering::Relaxed)).finish()
    }
}

impl PartialEq for LiveTap {
    /// Taps of one live view are equal.
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.dropped, &other.dropped)
    }
}

impl LiveTap {
    /// Offer a message; never blocks (a full queue drops and counts it).
    pub fn offer(&self, topic: &str, schema: &'static str, log_time: u64, body: &[u8]) {
        let message = LiveMessage { topic: topic.to_string(), schema, log_time, body: body.to_vec() };
        if self.tx.try_send(message).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// What the live view did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LiveStats {
    /// Messages logged on the server's channels.
    pub served: u64,
    /// Messages the queue dropped.
    pub dropped: u64,
}

/// A running live view.
pub struct LiveView {
    runtime: tokio::runtime::Runtime,
    server: WebSocketServerHandle,
    thread: JoinHandle<u64>,
    dropped: Arc<AtomicU64>,
    address: SocketAddr,
}

/// Parse `HOST:PORT` (port 0: any free one).
pub fn parse_address(arg: &str) -> Result<(String, u16), LiveError> {
    let (host, port) = arg.rsplit_once(':').ok_or_else(|| LiveError::Address(arg.to_string()))?;
    let port: u16 = port.parse().map_err(|_| LiveError::Address(arg.to_string()))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() {
        return Err(LiveError::Address(arg.to_string()));
    }
    Ok((host.to_string(), port))
}

impl LiveView {
    /// Start the server on `address` (HOST:PORT) with every fixed recording channel advertised;
    /// `thread_setup` runs first on each of its threads (on the wall clock: moving them to the
    /// background core(s)). Returns the view and the tap for the recorder.
    pub fn start(address: &str, thread_setup: Option<fn()>) -> Result<(Self, LiveTap), LiveError> {
        let (host, port) = parse_address(address)?;
        let ip = host.parse().unwrap_or(std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST));
        let mut builder = tokio::runtime::Builder::new_multi_thread();
        builder.worker_threads(1).thread_name("live-view").enable_all();
        if let Some(setup) = thread_setup {
            builder.on_thread_start(setup);
        }
        let runtime = builder.build().map_err(LiveError::Runtime)?;
        let context = Context::new();
        let server = runtime
            .block_on(
                WebSocketServer::new()
                    .name("subretinal")
                    .bind(host, port)
                    .message_backlog_size(CLIENT_BACKLOG)
                    .context(&context)
                    .tokio_runtime(runtime.handle())
                    .start(),
            )
            .map_err(|source| LiveError::Server { addr: address.to_string(), source })?;
        let address = SocketAddr::new(ip, server.port());
        let schema_texts: HashMap<&'static str, String> = schemas::all().into_iter().map(|s| (s.name, s.text)).collect();
        let mut channels = HashMap::new();
        for (topic, schema) in topics::ALL {
            if let Some(channel) = raw_channel(&context, topic, schema, &schema_texts) {
                channels.insert(topic.to_string(), channel);
            }
        }
        let (tx, rx) = sync_channel(LIVE_QUEUE);
        let dropped = Arc::new(AtomicU64::new(0));
        let thread = std::thread::Builder::new()
            .name("live-view".into())
            .spawn(move || {
                if let Some(setup) = thread_setup {
                    setup();
                }
                serve(rx, &context, channels, &schema_texts)
            })
            .map_err(LiveError::Thread)?;
        Ok((Self { runtime, server, thread, dropped: dropped.clone(), address }, LiveTap { tx, dropped }))
    }

    /// Where viewers connect.
    pub fn url(&self) -> String {
        format!("ws://{}", self.address)
    }

    pub fn clients(&self) -> usize {
        self.server.client_count()
    }

    /// Wait until a viewer has connected, or `timeout` passed; whether one did.
    pub fn wait_for_client(&self, timeout: Duration) -> bool {
        let start = Instant::now();
        while self.clients() == 0 {
            if start.elapsed() >= timeout {
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        true
    }

    /// Stop once the recorder's taps are gone (the recording finished): serve what is queued,
    /// close the server.
    pub fn stop(self) -> LiveStats {
        let served = self.thread.join().unwrap_or(0);
        self.runtime.block_on(self.server.stop().wait());
        LiveStats { served, dropped: self.dropped.load(Ordering::Relaxed) }
    }
}

fn raw_channel(context: &Arc<Context>, topic: &str, schema: &str, texts: &HashMap<&'static str, String>) -> Option<Arc<RawChannel>> {
    let text = texts.get(schema)?;
    let schema = Schema::new(schema, schemas::SCHEMA_ENCODING, text.clone().into_bytes());
    match ChannelBuilder::new(topic).message_encoding(schemas::MESSAGE_ENCODING).schema(schema).context(context).build_raw() {
        Ok(channel) => Some(channel),
        Err(e) => {
            tracing::warn!(topic, "live view: no channel: {e}");
            None
        }
    }
}

/// The live view's thread: log each queued message on its channel until the queue closes.
fn serve(rx: Receiver<LiveMessage>, context: &Arc<Context>, mut channels: HashMap<String, Arc<RawChannel>>, texts: &HashMap<&'static str, String>) -> u64 {
    let mut served = 0;
    for message in rx {
        if !channels.contains_key(&message.topic) {
            let Some(channel) = raw_channel(context, &message.topic, message.schema, texts) else { continue };
            channels.insert(message.topic.clone(), channel);
        }
        if let Some(channel) = channels.get(&message.topic) {
            channel.log_with_meta(&message.body, PartialMetadata::with_log_time(message.log_time));
            served += 1;
        }
    }
    served
}
