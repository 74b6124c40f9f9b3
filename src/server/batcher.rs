//! Micro-batching of feature extraction, off the async runtime.
//!
//! One dedicated thread owns the forward passes. candle already spreads one forward pass over the
//! cores, so concurrent passes would only time-slice: a single worker with batching is what
//! raises throughput with more clients.
//!
//! Dispatch rule (a lone request must cost no more than the forward pass): when the
//! worker is idle it dispatches the first image at once, together with whatever is already queued
//! (up to `max_batch`). It never waits for a batch to fill while the queue is empty, so a single
//! client never pays the window. Images that arrive while a batch runs queue up and form the next
//! batch, which is where batching comes from under load. An optional window (`max_wait` > 0)
//! extends only a batch that is already forming (two or more images), never a lone image. The
//! queue is bounded; a full queue is reported to the caller (HTTP 503) instead of growing.
//!
//! Inline passes: when nothing is queued and a forward slot is free, [`Batcher::embed`] runs the
//! image's forward pass on the calling thread (a tokio worker, inside `block_in_place`, which
//! hands the worker's other tasks to another thread) instead of handing it to a worker thread and
//! waiting for the reply. That batch of one is exactly what an idle worker would have run, minus
//! two thread wake-ups (to the worker and back), each tens of microseconds on a busy 2-core VM
//! and more when the woken core was idle. `workers` slots bound the forward passes in flight,
//! inline ones included.

use crate::localize::Localizer;
use image::RgbImage;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// What the worker calls on each batch (the real one is the [`Localizer`]; tests use fakes).
pub trait Embedder: Send + Sync + 'static {
    /// One descriptor per image, in order.
    fn embed_batch(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, String>;
}

impl Embedder for Localizer {
    fn embed_batch(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, String> {
        self.embed(images).map_err(|e| e.to_string())
    }
}

/// An embedding with how long it waited in the queue and how long its batch's forward pass took.
#[derive(Debug, Clone)]
pub struct Embedded {
    pub descriptor: Vec<f32>,
    /// From submission to the start of its batch's forward pass.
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

impl crate::util::Classify for BatchError {
    /// A full queue, a stopped worker or a failed extraction is never the request's fault.
    fn is_bad_input(&self) -> bool {
        match self {
            BatchError::Full(_) | BatchError::Stopped | BatchError::Failed(_) => false,
        }
    }
}

/// A counting semaphore over the forward passes in flight. Plain std: it is taken by the worker
/// threads and by callers running a pass inline (a tokio worker inside `block_in_place`, or a
/// blocking thread), never awaited.
struct Slots {
    free: Mutex<usize>,
    freed: Condvar,
}

impl Slots {
    fn try_take(&self) -> bool {
        let mut free = self.free.lock().unwrap_or_else(|e| e.into_inner());
        if *free == 0 {
            return false;
        }
        *free -= 1;
        true
    }

    fn take(&self) {
        let mut free = self.free.lock().unwrap_or_else(|e| e.into_inner());
        while *free == 0 {
            free = self.freed.wait(free).unwrap_or_else(|e| e.into_inner());
        }
        *free -= 1;
    }

    fn give(&self) {
        *self.free.lock().unwrap_or_else(|e| e.into_inner()) += 1;
        self.freed.notify_one();
    }
}

/// A taken slot, given back on drop (also if the extractor panics).
struct Slot<'a>(&'a Slots);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.give();
    }
}

struct Shared {
    embedder: Arc<dyn Embedder>,
    slots: Slots,
    /// Images submitted and not yet taken into a batch (an inline pass never overtakes them).
    queued: AtomicUsize,
}

#[derive(Clone)]
pub struct Batcher {
    tx: SyncSender<Job>,
    capacity: usize,
    shared: Arc<Shared>,
}

/// The descriptors of a batch of `n`, or the message every image of it gets.
fn check_batch(result: Result<Vec<Vec<f32>>, String>, n: usize) -> Result<Vec<Vec<f32>>, String> {
    match result {
        Ok(d) if d.len() == n => Ok(d),
        Ok(d) => Err(format!("the extractor returned {} descriptors for {n} images", d.len())),
        Err(m) => Err(m),
    }
}

/// True when `tokio::task::block_in_place` may be called here (it panics on a current-thread
/// runtime).
fn may_block_in_place() -> bool {
    tokio::runtime::Handle::try_current().is_ok_and(|h| h.runtime_flavor() == tokio::runtime::RuntimeFlavor::MultiThread)
}

impl Batcher {
    /// Start `workers` worker threads (at least one) and as many forward slots. The threads end
    /// when every `Batcher` clone is dropped. An idle worker takes the next batch from the shared
    /// queue; with more than one, batches run concurrently (useful when one forward pass leaves
    /// cores idle).
    pub fn start(embedder: Arc<dyn Embedder>, max_batch: usize, max_wait: Duration, capacity: usize, workers: usize) -> Self {
        let (tx, rx) = sync_channel::<Job>(capacity.max(1));
        let rx = Arc::new(Mutex::new(rx));
        let shared = Arc::new(Shared {
            embedder,
            slots: Slots { free: Mutex::new(workers.max(1)), freed: Condvar::new() },
            queued: AtomicUsize::new(0),
        });
        for i in 0..workers.max(1) {
            let (shared, rx) = (shared.clone(), rx.clone());
            std::thread::Builder::new()
                .name(format!("vloc-embed-{i}"))
                .spawn(move || worker(&shared, &rx, max_batch.max(1), max_wait))
                .expect("spawn an embedding thread");
        }
        Self { tx, capacity: capacity.max(1), shared }
    }

    /// Queue an image; the returned receiver yields its embedding.
    pub fn submit(&self, image: RgbImage) -> Result<tokio::sync::oneshot::Receiver<Result<Embedded, String>>, BatchError> {
        let (reply, rx) = tokio::sync::oneshot::channel();
        self.shared.queued.fetch_add(1, Ordering::SeqCst);
        match self.tx.try_send(Job { image, enqueued: Instant::now(), reply }) {
            Ok(()) => Ok(rx),
            Err(e) => {
                self.shared.queued.fetch_sub(1, Ordering::SeqCst);
                Err(match e {
                    TrySendError::Full(_) => BatchError::Full(self.capacity),
                    TrySendError::Disconnected(_) => BatchError::Stopped,
                })
            }
        }
    }

    /// A free forward slot, if no image is waiting for one.
    fn idle_slot(&self) -> Option<Slot<'_>> {
        let s = &self.shared;
        // `then`, not `then_some`: an eagerly built guard would be dropped on failure and give
        // back a slot that was never taken.
        (s.queued.load(Ordering::SeqCst) == 0 && s.slots.try_take()).then(|| Slot(&s.slots))
    }

    /// The forward pass of one image on this thread, in a slot already taken.
    fn run_inline(&self, image: RgbImage, _slot: Slot<'_>, enqueued: Instant) -> Result<Embedded, BatchError> {
        let start = Instant::now();
        let result = self.shared.embedder.embed_batch(std::slice::from_ref(&image));
        drop(image);
        let forward_ms = start.elapsed().as_secs_f64() * 1e3;
        metrics::histogram!("vloc_embed_batch_size").record(1.0);
        let mut d = check_batch(result, 1).map_err(BatchError::Failed)?;
        let descriptor = d.pop().expect("one descriptor");
        Ok(Embedded { descriptor, queue_ms: start.duration_since(enqueued).as_secs_f64() * 1e3, forward_ms, batch_size: 1 })
    }

    /// The embedding of one image: run inline when the extractor is idle (see the module doc),
    /// otherwise queued for the next batch.
    pub async fn embed(&self, image: RgbImage) -> Result<Embedded, BatchError> {
        let enqueued = Instant::now();
        if may_block_in_place() {
            if let Some(slot) = self.idle_slot() {
                return tokio::task::block_in_place(move || self.run_inline(image, slot, enqueued));
            }
        }
        let rx = self.submit(image)?;
        rx.await.map_err(|_| BatchError::Stopped)?.map_err(BatchError::Failed)
    }

    /// Blocking variant for synchronous callers (agents running on a blocking thread): inline
    /// when the extractor is idle, as [`embed`](Self::embed).
    pub fn embed_blocking(&self, image: RgbImage) -> Result<Embedded, BatchError> {
        let enqueued = Instant::now();
        if let Some(slot) = self.idle_slot() {
            return self.run_inline(image, slot, enqueued);
        }
        let rx = self.submit(image)?;
        rx.blocking_recv().map_err(|_| BatchError::Stopped)?.map_err(BatchError::Failed)
    }
}

/// The next batch after `first`: everything already queued (up to `max_batch`), then, only if
/// that already makes a batch of two or more, whatever arrives within `max_wait`.
fn next_batch<T>(rx: &Receiver<T>, first: T, max_batch: usize, max_wait: Duration) -> Vec<T> {
    let mut batch = vec![first];
    while batch.len() < max_batch {
        match rx.try_recv() {
            Ok(j) => batch.push(j),
            Err(TryRecvError::Empty) | Err(TryRecvError::Disconnected) => break,
        }
    }
    if batch.len() > 1 && !max_wait.is_zero() {
        let deadline = Instant::now() + max_wait;
        while batch.len() < max_batch {
            match rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(j) => batch.push(j),
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => break,
            }
        }
    }
    batch
}

fn worker(shared: &Shared, rx: &Mutex<Receiver<Job>>, max_batch: usize, max_wait: Duration) {
    // Reused across batches: the image vector would otherwise be reallocated on every batch.
    let mut images: Vec<RgbImage> = Vec::with_capacity(max_batch);
    loop {
        // The queue is held only while taking a batch, not while running it. The slot is taken
        // before the batch is formed, so images that arrive while an inline pass holds the last
        // slot join this batch.
        let (mut jobs, _slot) = {
            let Ok(rx) = rx.lock() else { return };
            let Ok(first) = rx.recv() else { return };
            shared.slots.take();
            let slot = Slot(&shared.slots);
            let jobs = next_batch(&rx, first, max_batch, max_wait);
            shared.queued.fetch_sub(jobs.len(), Ordering::SeqCst);
            (jobs, slot)
        };
        let start = Instant::now();
        images.clear();
        images.extend(jobs.iter_mut().map(|j| std::mem::take(&mut j.image)));
        let result = shared.embedder.embed_batch(&images);
        // Free the decoded pixels on this thread now rather than keeping the last batch alive.
        images.clear();
        let forward_ms = start.elapsed().as_secs_f64() * 1e3;
        let n = jobs.len();
        metrics::histogram!("vloc_embed_batch_size").record(n as f64);
        match check_batch(result, n) {
            Ok(descs) => {
                for (job, descriptor) in jobs.into_iter().zip(descs) {
                    let queue_ms = start.duration_since(job.enqueued).as_secs_f64() * 1e3;
                    let _ = job.reply.send(Ok(Embedded { descriptor, queue_ms, forward_ms, batch_size: n }));
                }
            }
            Err(msg) => {
                for job in jobs {
                    let _ = job.reply.send(Err(msg.clone()));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;
    use std::sync::mpsc::{channel, Sender};

    /// Records each batch's size; optionally blocks each batch until released.
    struct Fake {
        sizes: Mutex<Vec<usize>>,
        started: Mutex<Sender<usize>>,
        gate: Option<Mutex<Receiver<()>>>,
    }

    impl Embedder for Fake {
        fn embed_batch(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, String> {
            self.sizes.lock().unwrap().push(images.len());
            let _ = self.started.lock().unwrap().send(images.len());
            if let Some(g) = &self.gate {
                g.lock().unwrap().recv().map_err(|e| e.to_string())?;
            }
            Ok(images.iter().map(|i| vec![i.width() as f32]).collect())
        }
    }

    fn fake(gated: bool) -> (Arc<Fake>, Receiver<usize>, Option<Sender<()>>) {
        let (started_tx, started_rx) = channel();
        let (gate_tx, gate_rx) = channel();
        let f = Arc::new(Fake {
            sizes: Mutex::new(Vec::new()),
            started: Mutex::new(started_tx),
            gate: gated.then(|| Mutex::new(gate_rx)),
        });
        (f, started_rx, gated.then_some(gate_tx))
    }

    // Regression: a lone image is dispatched at once, not after the batch window.
    // With a one-hour window, any wait for the window would stall this test (and report a queue
    // time of an hour); the bound below is far from both.
    #[test]
    fn a_lone_image_does_not_wait_for_the_window() {
        let (f, _started, _) = fake(false);
        let b = Batcher::start(f.clone(), 8, Duration::from_secs(3600), 4, 1);
        for w in 1..=3u32 {
            let e = b.embed_blocking(RgbImage::new(w, 1)).unwrap();
            assert_eq!((e.batch_size, e.descriptor.clone()), (1, vec![w as f32]));
            assert!(e.queue_ms < 60_000.0, "queued {} ms", e.queue_ms);
        }
        assert_eq!(*f.sizes.lock().unwrap(), vec![1, 1, 1]);
    }

    // Images that arrive while a batch runs form the next batch (up to max_batch), in order.
    #[test]
    fn images_queued_during_a_batch_are_coalesced() {
        let (f, started, gate) = fake(true);
        let gate = gate.unwrap();
        let b = Batcher::start(f.clone(), 3, Duration::ZERO, 16, 1);
        let first = b.submit(RgbImage::new(1, 1)).unwrap();
        assert_eq!(started.recv().unwrap(), 1, "the first image runs alone");
        let rest: Vec<_> = (2..=5u32).map(|w| b.submit(RgbImage::new(w, 1)).unwrap()).collect();
        for _ in 0..3 {
            gate.send(()).unwrap();
        }
        let widths = |r: tokio::sync::oneshot::Receiver<Result<Embedded, String>>| {
            let e = r.blocking_recv().unwrap().unwrap();
            (e.descriptor[0] as u32, e.batch_size)
        };
        assert_eq!(widths(first), (1, 1));
        let got: Vec<(u32, usize)> = rest.into_iter().map(widths).collect();
        assert_eq!(got, vec![(2, 3), (3, 3), (4, 3), (5, 1)]);
        assert_eq!(*f.sizes.lock().unwrap(), vec![1, 3, 1]);
    }

    // With two workers, a second image runs while the first batch is still running.
    #[test]
    fn two_workers_run_batches_concurrently() {
        let (f, started, gate) = fake(true);
        let gate = gate.unwrap();
        let b = Batcher::start(f.clone(), 8, Duration::ZERO, 16, 2);
        let first = b.submit(RgbImage::new(1, 1)).unwrap();
        assert_eq!(started.recv().unwrap(), 1);
        let second = b.submit(RgbImage::new(2, 1)).unwrap();
        // Both batches have started before either is released.
        assert_eq!(started.recv().unwrap(), 1);
        gate.send(()).unwrap();
        gate.send(()).unwrap();
        assert_eq!(first.blocking_recv().unwrap().unwrap().descriptor, vec![1.0]);
        assert_eq!(second.blocking_recv().unwrap().unwrap().descriptor, vec![2.0]);
    }

    // The window extends a batch that is already forming (two images waiting) but not a lone one.
    #[test]
    fn the_window_only_extends_a_forming_batch() {
        let (tx, rx) = sync_channel::<u32>(8);
        tx.send(2).unwrap();
        // The late item comes after the batch of two has formed; the sender then hangs up, which
        // ends the window (so the test never waits for the hour).
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            tx.send(3).unwrap();
        });
        assert_eq!(next_batch(&rx, 1, 8, Duration::from_secs(3600)), vec![1, 2, 3]);
        t.join().unwrap();
        assert_eq!(next_batch(&rx, 7, 8, Duration::from_secs(3600)), vec![7]);
        // Connected and empty: a lone item is returned at once, window or not.
        let (_tx2, rx2) = sync_channel::<u32>(8);
        assert_eq!(next_batch(&rx2, 9, 8, Duration::from_secs(3600)), vec![9]);
    }

    /// Counts forward passes in flight (the maximum seen) and which threads ran them.
    #[derive(Default)]
    struct Counting {
        now: AtomicUsize,
        max: AtomicUsize,
        on_workers: AtomicUsize,
        elsewhere: AtomicUsize,
        sizes: Mutex<Vec<usize>>,
    }

    impl Embedder for Counting {
        fn embed_batch(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, String> {
            let n = self.now.fetch_add(1, Ordering::SeqCst) + 1;
            self.max.fetch_max(n, Ordering::SeqCst);
            let on_worker = std::thread::current().name().is_some_and(|t| t.starts_with("vloc-embed-"));
            (if on_worker { &self.on_workers } else { &self.elsewhere }).fetch_add(1, Ordering::SeqCst);
            self.sizes.lock().unwrap().push(images.len());
            std::thread::sleep(Duration::from_millis(3));
            self.now.fetch_sub(1, Ordering::SeqCst);
            Ok(images.iter().map(|i| vec![i.width() as f32]).collect())
        }
    }

    // An idle extractor runs a lone image on the caller's thread (no hand-off to a worker).
    #[test]
    fn an_idle_extractor_runs_the_image_inline() {
        let f = Arc::new(Counting::default());
        let b = Batcher::start(f.clone(), 8, Duration::ZERO, 16, 2);
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).build().unwrap();
        for w in 1..=3u32 {
            let e = rt.block_on(b.embed(RgbImage::new(w, 1))).unwrap();
            assert_eq!((e.descriptor, e.batch_size), (vec![w as f32], 1));
        }
        assert_eq!(b.embed_blocking(RgbImage::new(9, 1)).unwrap().descriptor, vec![9.0]);
        assert_eq!((f.elsewhere.load(Ordering::SeqCst), f.on_workers.load(Ordering::SeqCst)), (4, 0));
        // A current-thread runtime cannot block in place: the image goes through the queue.
        let ct = tokio::runtime::Builder::new_current_thread().build().unwrap();
        assert_eq!(ct.block_on(b.embed(RgbImage::new(5, 1))).unwrap().descriptor, vec![5.0]);
        assert_eq!(f.on_workers.load(Ordering::SeqCst), 1);
    }

    // Under load (inline and queued passes mixed) no more than `workers` passes run at once,
    // every image gets its own descriptor, and queued images are batched.
    #[test]
    fn inline_and_queued_passes_share_the_worker_bound() {
        for workers in [1usize, 2] {
            let f = Arc::new(Counting::default());
            let b = Batcher::start(f.clone(), 4, Duration::ZERO, 64, workers);
            let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
            let got: Vec<Vec<f32>> = rt.block_on(async {
                let tasks: Vec<_> = (1..=40u32)
                    .map(|w| {
                        let b = b.clone();
                        tokio::spawn(async move { b.embed(RgbImage::new(w, 1)).await.unwrap().descriptor })
                    })
                    .collect();
                let mut out = Vec::new();
                for t in tasks {
                    out.push(t.await.unwrap());
                }
                out
            });
            assert_eq!(got, (1..=40).map(|w| vec![w as f32]).collect::<Vec<_>>());
            assert!(f.max.load(Ordering::SeqCst) <= workers, "{} passes at once with {workers} slots", f.max.load(Ordering::SeqCst));
            let sizes = f.sizes.lock().unwrap();
            assert_eq!(sizes.iter().sum::<usize>(), 40);
            assert!(sizes.iter().any(|&n| n > 1), "no batch formed: {sizes:?}");
        }
    }

    #[test]
    fn a_failed_batch_fails_each_of_its_images() {
        struct Bad;
        impl Embedder for Bad {
            fn embed_batch(&self, _: &[RgbImage]) -> Result<Vec<Vec<f32>>, String> {
                Ok(vec![])
            }
        }
        let b = Batcher::start(Arc::new(Bad), 4, Duration::ZERO, 4, 1);
        let e = b.embed_blocking(RgbImage::new(1, 1)).unwrap_err();
        assert!(e.to_string().contains("0 descriptors for 1 images"), "{e}");
    }
}
