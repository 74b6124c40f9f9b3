//! Micro-batching of feature extraction, off the async runtime.
//!
//! One dedicated thread owns the forward passes: it takes the first queued image, then waits up
//! to `max_wait` for more (up to `max_batch`), and embeds them in one call. candle already spreads
//! one forward pass over the cores, so concurrent passes would only time-slice: a single worker
//! with batching is what raises throughput with more clients. The queue is bounded; a full queue
//! is reported to the caller (HTTP 503) instead of growing without limit.

use crate::localize::Localizer;
use image::RgbImage;
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// An embedding with how long it waited in the queue and how long its batch's forward pass took.
#[derive(Debug, Clone)]
pub struct Embedded {
    pub descriptor: Vec<f32>,
    pub queue_ms: f64,
    pub forward_ms: f64,
    pub batch_size: usize,
}

struct Job {
    image: RgbImage,
    enqueued: Instant,
    reply: tokio::sync::oneshot::Sender<Result<Embedded, String>>,
}

#[derive(Debug, thiserror::Error)]
pub enum BatchError {
    #[error("feature extraction queue is full ({0} images waiting): retry later")]
    Full(usize),
    #[error("feature extraction worker has stopped")]
    Stopped,
    #[error("feature extraction failed: {0}")]
    Failed(String),
}

#[derive(Clone)]
pub struct Batcher {
    tx: SyncSender<Job>,
    capacity: usize,
}

impl Batcher {
    /// Start the worker thread. It ends when every `Batcher` clone is dropped.
    pub fn start(localizer: Arc<Localizer>, max_batch: usize, max_wait: Duration, capacity: usize) -> Self {
        let (tx, rx) = sync_channel::<Job>(capacity.max(1));
        std::thread::Builder::new()
            .name("vloc-embed".into())
            .spawn(move || worker(localizer, rx, max_batch.max(1), max_wait))
            .expect("spawn the embedding thread");
        Self { tx, capacity: capacity.max(1) }
    }

    /// Queue an image; the returned receiver yields its embedding.
    pub fn submit(&self, image: RgbImage) -> Result<tokio::sync::oneshot::Receiver<Result<Embedded, String>>, BatchError> {
        let (reply, rx) = tokio::sync::oneshot::channel();
        match self.tx.try_send(Job { image, enqueued: Instant::now(), reply }) {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(_)) => Err(BatchError::Full(self.capacity)),
            Err(TrySendError::Disconnected(_)) => Err(BatchError::Stopped),
        }
    }

    pub async fn embed(&self, image: RgbImage) -> Result<Embedded, BatchError> {
        let rx = self.submit(image)?;
        rx.await.map_err(|_| BatchError::Stopped)?.map_err(BatchError::Failed)
    }

    /// Blocking variant for synchronous callers (agents running on a blocking thread).
    pub fn embed_blocking(&self, image: RgbImage) -> Result<Embedded, BatchError> {
        let rx = self.submit(image)?;
        rx.blocking_recv().map_err(|_| BatchError::Stopped)?.map_err(BatchError::Failed)
    }
}

fn worker(localizer: Arc<Localizer>, rx: Receiver<Job>, max_batch: usize, max_wait: Duration) {
    while let Ok(first) = rx.recv() {
        let mut jobs = vec![first];
        let deadline = Instant::now() + max_wait;
        while jobs.len() < max_batch {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok(j) => jobs.push(j),
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        let start = Instant::now();
        let images: Vec<RgbImage> = jobs.iter_mut().map(|j| std::mem::take(&mut j.image)).collect();
        let result = localizer.embed(&images);
        let forward_ms = start.elapsed().as_secs_f64() * 1e3;
        let n = jobs.len();
        metrics::histogram!("vloc_embed_batch_size").record(n as f64);
        match result {
            Ok(descs) => {
                for (job, descriptor) in jobs.into_iter().zip(descs) {
                    let queue_ms = start.duration_since(job.enqueued).as_secs_f64() * 1e3;
                    let _ = job.reply.send(Ok(Embedded { descriptor, queue_ms, forward_ms, batch_size: n }));
                }
            }
            Err(e) => {
                let msg = e.to_string();
                for job in jobs {
                    let _ = job.reply.send(Err(msg.clone()));
                }
            }
        }
    }
}
