//! Writing segments: [`Persist`] hands every batch taken to a thread of its own that appends
//! it to the open segment, rotates, flushes and removes segments, and rewrites the priorities.

use super::*;
use crate::{PrioritizedConfig, PriorityState};
use apex_proto::tensor_file::{self, FileError};
use apex_proto::wire::TransitionBatch;
use apex_telemetry::{Counter, Gauge, Metrics};
use mcap::WriteOptions;
use mcap::records::MessageHeader;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime};

pub(super) fn write_priorities(
    path: &Path,
    s: &PriorityState,
    alpha: f64,
) -> Result<(), FileError> {
    let meta = [
        ("first_key".to_string(), s.first_key.to_string()),
        ("max_priority".to_string(), s.max_priority.to_string()),
        ("sampled_batches".to_string(), s.sampled_batches.to_string()),
        ("alpha".to_string(), alpha.to_string()),
    ];
    let t = [("scaled".to_string(), vec![s.scaled.len()], &s.scaled[..])];
    tensor_file::save(path, PRIORITIES_FORMAT, VERSION, &meta, &t)
}

/// What the writer has done (in `replay-stats.json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PersistStats {
    /// Rows flushed to segments.
    pub persisted: u64,
    /// Rows taken but never written: the queue to the disk was full or too far behind
    /// (`queue_bytes`, `queue_s`), or a write failed.
    pub not_persisted: u64,
    pub write_failures: u64,
    /// Bytes of the segments kept now, the rows they hold, and the bytes per row.
    pub disk_bytes: u64,
    pub rows_on_disk: u64,
    pub bytes_per_row: f64,
}

struct PersistMetrics {
    persisted: Counter,
    not_persisted: Counter,
    failures: Counter,
    queued: Gauge,
    waited: Gauge,
    disk: Gauge,
}

impl PersistMetrics {
    fn new(m: &Metrics) -> Self {
        Self {
            persisted: m.counter("apex_replay_persisted_total", "Transitions flushed to the replay's segments (they survive a crash).", &[]),
            not_persisted: m.counter("apex_replay_not_persisted_total", "Transitions taken but not written to segments: the disk queue was full or too far behind, or a write failed (they are in memory only).", &[]),
            failures: m.counter("apex_replay_segment_write_failures_total", "Segment or priorities writes that failed (disk full, permission, EIO); the writer goes on with a new segment after a pause.", &[]),
            queued: m.gauge("apex_replay_persist_queue_bytes", "Bytes of batches waiting for the disk.", &[]),
            waited: m.gauge("apex_replay_persist_queue_seconds", "How long the oldest batch waiting for the disk has waited.", &[]),
            disk: m.gauge("apex_replay_segment_bytes", "Bytes of the replay's segment files.", &[]),
        }
    }
}

enum Job {
    Batch {
        first_key: u64,
        rows: u64,
        data: Vec<u8>,
    },
    Priorities(PriorityState),
}

/// The replay server's side of persistence: hands batches to the writer thread without
/// waiting, or counts them as not persisted when its queue is full.
pub struct Persist {
    tx: Option<mpsc::Sender<Job>>,
    /// Buffers the writer is done with, to encode the next batches into (no allocation, no
    /// page faults per batch).
    spare: mpsc::Receiver<Vec<u8>>,
    thread: Option<std::thread::JoinHandle<()>>,
    queued: Arc<AtomicU64>,
    limit: u64,
    /// Jobs sent and not yet taken by the writer, numbered, with when they were sent; the
    /// front's age is how far the disk is behind.
    sent: VecDeque<(u64, Instant)>,
    jobs: u64,
    /// Jobs the writer has taken.
    taken: Arc<AtomicU64>,
    max_wait: Duration,
    every: Duration,
    last_priorities: Instant,
    /// Rows kept in memory only since the queue last filled; `None` while it has room.
    behind: Option<u64>,
    buf: Vec<u8>,
    m: Arc<PersistMetrics>,
    disk: Arc<AtomicU64>,
    rows_on_disk: Arc<AtomicU64>,
}

impl Persist {
    /// Starts the writer in `dir` (created), going on from `recovered`'s segments when given.
    pub fn start(
        dir: &Path,
        cfg: &PersistConfig,
        replay: &PrioritizedConfig,
        meta: SegmentMeta,
        recovered: Option<&Recovered>,
        metrics: &Metrics,
    ) -> Result<Self, SegmentError> {
        cfg.validate()?;
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let m = Arc::new(PersistMetrics::new(metrics));
        let (tx, rx) = mpsc::channel();
        let (give_back, spare) = mpsc::channel();
        let queued = Arc::new(AtomicU64::new(0));
        let taken = Arc::new(AtomicU64::new(0));
        let disk = Arc::new(AtomicU64::new(0));
        let rows_on_disk = Arc::new(AtomicU64::new(0));
        let closed: VecDeque<Closed> = recovered
            .map(|r| r.segments.to_vec())
            .unwrap_or_default()
            .into_iter()
            .map(|(rows, end_key, path)| Closed {
                rows,
                bytes: std::fs::metadata(&path).map_or(0, |m| m.len()),
                end_key,
                path,
            })
            .collect();
        let mut w = Writer {
            dir: dir.to_path_buf(),
            cfg: cfg.clone(),
            alpha: replay.alpha,
            capacity: replay.capacity as u64,
            meta,
            open: None,
            closed,
            newest_end: recovered.map_or(0, |r| r.replay.inserted()),
            retry_at: None,
            queued: queued.clone(),
            taken: taken.clone(),
            disk: disk.clone(),
            rows_on_disk: rows_on_disk.clone(),
            m: m.clone(),
            give_back,
        };
        let thread = std::thread::Builder::new()
            .name("segments".into())
            .spawn(move || w.run(rx))
            .map_err(io(dir))?;
        Ok(Self {
            tx: Some(tx),
            spare,
            thread: Some(thread),
            queued,
            limit: cfg.queue_bytes,
            sent: VecDeque::new(),
            jobs: 0,
            taken,
            max_wait: Duration::from_secs_f64(cfg.queue_s),
            every: Duration::from_secs_f64(cfg.priorities_every_s),
            last_priorities: Instant::now(),
            behind: None,
            buf: Vec::new(),
            m,
            disk,
            rows_on_disk,
        })
    }

    /// Queues a batch the replay took at `first_key`.
    pub fn append(&mut self, first_key: u64, b: &TransitionBatch) {
        let rows = b.rows.len() as u64;
        if self.buf.capacity() == 0
            && let Ok(spare) = self.spare.try_recv()
        {
            self.buf = spare;
        }
        let batch = *b;
        Record { first_key, batch }.encode(&mut self.buf);
        let (len, queued) = (self.buf.len() as u64, self.queued.load(Ordering::Relaxed));
        let waited = self.waited();
        if queued + len > self.limit || waited > self.max_wait {
            self.m.not_persisted.inc(rows);
            if self.behind.is_none() {
                tracing::warn!(
                    queue_bytes = self.limit,
                    queue_s = self.max_wait.as_secs_f64(),
                    waited_s = waited.as_secs_f64(),
                    "the disk is behind: batches are kept in memory only until it catches up (counted in apex_replay_not_persisted_total)"
                );
            }
            *self.behind.get_or_insert(0) += rows;
            return;
        }
        // Caught up only once the queue is half empty: a queue that hovers at its limit would
        // log at every batch.
        if queued <= self.limit / 2
            && waited <= self.max_wait / 2
            && let Some(n) = self.behind.take()
        {
            tracing::info!(
                not_persisted = n,
                "the disk caught up: batches are persisted again"
            );
        }
        self.queued.fetch_add(len, Ordering::Relaxed);
        let data = std::mem::take(&mut self.buf);
        let job = Job::Batch {
            first_key,
            rows,
            data,
        };
        if !self.send(job) {
            self.m.not_persisted.inc(rows);
        }
    }

    /// Whether the priorities file is due.
    pub fn priorities_due(&self) -> bool {
        self.last_priorities.elapsed() >= self.every
    }

    pub fn priorities(&mut self, state: PriorityState) {
        self.last_priorities = Instant::now();
        // A stopped writer was said once; the next recovery finds the older priorities.
        let _ = self.send(Job::Priorities(state));
    }

    /// How long the oldest job the writer has not taken yet has waited.
    fn waited(&mut self) -> Duration {
        let taken = self.taken.load(Ordering::Acquire);
        while self.sent.front().is_some_and(|&(job, _)| job < taken) {
            self.sent.pop_front();
        }
        let waited = self
            .sent
            .front()
            .map_or(Duration::ZERO, |(_, t)| t.elapsed());
        self.m.waited.set(waited.as_secs_f64());
        waited
    }

    /// Hands `job` to the writer; `false` when it has stopped.
    fn send(&mut self, job: Job) -> bool {
        // The writer ends only when this side is dropped; a panic there is a bug, logged once.
        let Some(tx) = &self.tx else {
            return false;
        };
        if tx.send(job).is_err() {
            tracing::error!("the segment writer has stopped: nothing more is persisted");
            self.tx = None;
            return false;
        }
        self.sent.push_back((self.jobs, Instant::now()));
        self.jobs += 1;
        true
    }

    /// Writes `state`, closes the open segment and waits for the writer to finish.
    pub fn close(mut self, state: PriorityState) -> PersistStats {
        self.priorities(state);
        self.tx = None;
        if let Some(t) = self.thread.take()
            && t.join().is_err()
        {
            tracing::error!("the segment writer panicked");
        }
        self.stats()
    }

    pub fn stats(&self) -> PersistStats {
        let persisted = self.m.persisted.get();
        let disk_bytes = self.disk.load(Ordering::Relaxed);
        let rows_on_disk = self.rows_on_disk.load(Ordering::Relaxed);
        PersistStats {
            persisted,
            not_persisted: self.m.not_persisted.get(),
            write_failures: self.m.failures.get(),
            disk_bytes,
            rows_on_disk,
            bytes_per_row: disk_bytes as f64 / rows_on_disk.max(1) as f64,
        }
    }
}

impl Drop for Persist {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[derive(Clone)]
struct Closed {
    rows: u64,
    end_key: u64,
    bytes: u64,
    path: PathBuf,
}

struct Open {
    w: mcap::Writer<BufWriter<File>>,
    /// The same file, for `fsync`.
    file: File,
    channel: u16,
    end_key: u64,
    rows: u64,
    /// Rows written since the last flush.
    unflushed: u64,
    messages: u32,
    path: PathBuf,
}

/// The writer thread: appends, flushes on its clock, rotates and removes segments.
struct Writer {
    dir: PathBuf,
    cfg: PersistConfig,
    alpha: f64,
    capacity: u64,
    meta: SegmentMeta,
    open: Option<Open>,
    closed: VecDeque<Closed>,
    /// One past the newest key taken.
    newest_end: u64,
    /// After a failed write: no new segment before this.
    retry_at: Option<Instant>,
    queued: Arc<AtomicU64>,
    taken: Arc<AtomicU64>,
    disk: Arc<AtomicU64>,
    rows_on_disk: Arc<AtomicU64>,
    m: Arc<PersistMetrics>,
    give_back: mpsc::Sender<Vec<u8>>,
}

impl Writer {
    fn run(&mut self, rx: mpsc::Receiver<Job>) {
        // The recovered segments' bytes count from the start, not from the first flush (which
        // a full disk may hold off for long).
        self.account();
        let every = Duration::from_secs_f64(self.cfg.flush_every_s);
        let mut last_flush = Instant::now();
        loop {
            let wait = every.saturating_sub(last_flush.elapsed());
            let job = rx.recv_timeout(wait);
            if job.is_ok() {
                self.taken.fetch_add(1, Ordering::Release);
            }
            match job {
                Ok(Job::Batch {
                    first_key,
                    rows,
                    data,
                }) => {
                    self.queued.fetch_sub(data.len() as u64, Ordering::Relaxed);
                    self.m
                        .queued
                        .set(self.queued.load(Ordering::Relaxed) as f64);
                    self.newest_end = first_key + rows;
                    if let Err(e) = self.append(first_key, rows, &data) {
                        self.failed("segment write", &e);
                    }
                    let _ = self.give_back.send(data);
                }
                Ok(Job::Priorities(s)) => {
                    let path = self.dir.join(PRIORITIES);
                    if let Err(e) = write_priorities(&path, &s, self.alpha) {
                        self.m.failures.inc(1);
                        tracing::warn!(error = %e, "replay priorities not written; retried at the next interval");
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
            if last_flush.elapsed() >= every {
                last_flush = Instant::now();
                if let Err(e) = self.flush() {
                    self.failed("segment flush", &e);
                }
            }
        }
        if let Err(e) = self.close_open() {
            self.failed("segment close", &e);
        }
    }

    fn append(&mut self, first_key: u64, rows: u64, data: &[u8]) -> Result<(), String> {
        if self
            .open
            .as_ref()
            .is_some_and(|o| o.rows >= self.cfg.segment_rows)
            && let Err(e) = self.close_open()
        {
            self.m.not_persisted.inc(rows);
            return Err(e);
        }
        if self.open.is_none() {
            if self.retry_at.is_some_and(|t| Instant::now() < t) {
                self.m.not_persisted.inc(rows);
                return Ok(());
            }
            self.retry_at = None;
            match self.create(first_key) {
                Ok(o) => self.open = Some(o),
                Err(e) => {
                    self.m.not_persisted.inc(rows);
                    return Err(e);
                }
            }
        }
        let Some(o) = self.open.as_mut() else {
            return Ok(());
        };
        let time = SystemTime::now()
            .duration_since(SystemTime::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let header = MessageHeader {
            channel_id: o.channel,
            sequence: o.messages,
            log_time: time,
            publish_time: time,
        };
        // Counted before the write: a failure below loses them.
        (o.rows, o.unflushed, o.messages) = (o.rows + rows, o.unflushed + rows, o.messages + 1);
        o.end_key = first_key + rows;
        o.w.write_to_known_channel(&header, data)
            .map_err(|e| e.to_string())
    }

    fn create(&mut self, first_key: u64) -> Result<Open, String> {
        let path = self.dir.join(segment_name(first_key));
        // Only a segment with no readable row can have this name already (a replay killed
        // before its newest segment's first flush: recovery lists it, 0 rows ending here).
        // Its entry goes with its bytes: left, its eviction would delete the new rows' file.
        self.closed.retain(|c| c.path != path);
        let file = File::create(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        // The new segment's name, durable before its first flush says its rows are.
        apex_proto::fsync(&self.dir).map_err(|e| format!("{}: {e}", self.dir.display()))?;
        let sync = file.try_clone().map_err(|e| e.to_string())?;
        let options = self
            .cfg
            .compression
            .options(WriteOptions::new())
            .profile("apex-replay")
            .library(concat!("apex ", env!("CARGO_PKG_VERSION")))
            .chunk_size(Some(4 << 20));
        let mut w = options
            .create(BufWriter::new(file))
            .map_err(|e| e.to_string())?;
        let schema = w
            .add_schema(SCHEMA, SCHEMA_ENCODING, LAYOUT.as_bytes())
            .map_err(|e| e.to_string())?;
        let channel = w
            .add_channel(schema, TOPIC, ENCODING, &self.meta.channel())
            .map_err(|e| e.to_string())?;
        Ok(Open {
            w,
            file: sync,
            channel,
            end_key: first_key,
            rows: 0,
            unflushed: 0,
            messages: 0,
            path,
        })
    }

    /// Closes the open chunk and syncs it: its rows now survive a crash.
    fn flush(&mut self) -> Result<(), String> {
        let Some(o) = self.open.as_mut().filter(|o| o.unflushed > 0) else {
            return Ok(());
        };
        o.w.flush().map_err(|e| e.to_string())?;
        o.file.sync_data().map_err(|e| e.to_string())?;
        self.m.persisted.inc(o.unflushed);
        o.unflushed = 0;
        self.account();
        Ok(())
    }

    /// Finishes the open segment (summary and indexes), then removes what eviction passed.
    fn close_open(&mut self) -> Result<(), String> {
        let Some(mut o) = self.open.take() else {
            return Ok(());
        };
        let closed = Closed {
            rows: o.rows,
            end_key: o.end_key,
            bytes: 0,
            path: o.path.clone(),
        };
        self.closed.push_back(closed);
        let finished = o.w.finish().map_err(|e| e.to_string());
        drop(o.w);
        if let Err(e) = finished.and_then(|_| o.file.sync_data().map_err(|e| e.to_string())) {
            // Its rows since the last flush did not reach the disk.
            self.m.not_persisted.inc(o.unflushed);
            return Err(e);
        }
        self.m.persisted.inc(o.unflushed);
        self.account();
        Ok(())
    }

    /// Removes segments FIFO eviction has passed and counts the bytes kept.
    fn account(&mut self) {
        while let Some(c) = self.closed.front()
            && c.end_key.saturating_add(self.capacity) <= self.newest_end
        {
            if let Err(e) = std::fs::remove_file(&c.path) {
                tracing::warn!(path = %c.path.display(), error = %e, "an evicted segment was not removed");
            }
            self.closed.pop_front();
        }
        for c in self.closed.iter_mut().filter(|c| c.bytes == 0) {
            c.bytes = std::fs::metadata(&c.path).map_or(0, |m| m.len());
        }
        let open = self.open.as_ref();
        let open_bytes = open
            .and_then(|o| std::fs::metadata(&o.path).ok())
            .map_or(0, |m| m.len());
        let total = self.closed.iter().map(|c| c.bytes).sum::<u64>() + open_bytes;
        let rows = self.closed.iter().map(|c| c.rows).sum::<u64>() + open.map_or(0, |o| o.rows);
        self.disk.store(total, Ordering::Relaxed);
        self.rows_on_disk.store(rows, Ordering::Relaxed);
        self.m.disk.set(total as f64);
    }

    /// A write failed: the open segment is given up (what it flushed stays readable), and a
    /// new one starts after a pause.
    fn failed(&mut self, what: &str, e: &str) {
        self.m.failures.inc(1);
        if let Some(o) = self.open.take() {
            self.m.not_persisted.inc(o.unflushed);
            self.closed.push_back(Closed {
                rows: o.rows,
                end_key: o.end_key,
                bytes: 0,
                path: o.path,
            });
            // Dropping the writer tries to finish the file; on a failing disk that fails too.
            drop(o.w);
        }
        self.retry_at = Some(Instant::now() + RETRY_AFTER);
        tracing::warn!(
            error = e,
            retry_s = RETRY_AFTER.as_secs(),
            "replay {what} failed: training goes on, the transitions meanwhile are in memory only"
        );
    }
}
