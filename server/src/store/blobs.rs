//! Large artifacts as content-addressed files beside the database.
//!
//! Why: SQLite holds at most 10^9 bytes in one blob (PostgreSQL's `bytea` about as much), and
//! a blob is written and read whole, in memory. An artifact above the inline threshold is a
//! file instead, named by its SHA-256 in one directory, so the upload limit is the disk's and
//! the bytes are streamed rather than buffered. The database row (sha256, size, `in_file`)
//! is written only once the file is durable:
//!
//! 1. the bytes stream into a temporary file in the directory while they are hashed and
//!    counted (over the limit: refused at once, the temporary file removed);
//! 2. the file is fsynced, renamed to its hash and the directory fsynced;
//! 3. then the row. A crash in between leaves a temporary file (removed at the next start)
//!    or a file no row names (harmless: the next upload of the same bytes reuses its name).
//!
//! Reads are verified: a file's bytes must hash to its name. A mismatch is logged, counted
//! (`opesel_artifact_files_damaged_total`) and remembered, so readiness reports it until the
//! artifact is uploaded again (which replaces the file) or the coordinator restarts.

use std::collections::BTreeSet;
use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use sha2::{Digest, Sha256};

use opesel_protocol::ArtifactHash;

use crate::metrics::Metrics;

/// The prefix of temporary files in the directory (a hash never starts with a dot).
const TEMP_PREFIX: &str = ".tmp-";

/// Bytes buffered before they are written to a file (and moved to a blocking thread).
pub const WRITE_CHUNK: usize = 1 << 20;

/// Bytes read at a time when a file is streamed out.
const READ_CHUNK: usize = 256 << 10;

/// Why storing or reading an artifact file failed.
#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    /// More bytes arrived than the limit allows.
    #[error("over the limit of {limit} bytes")]
    TooLarge {
        /// The limit, in bytes.
        limit: u64,
    },
    /// The disk is full (ENOSPC, EDQUOT): nothing was stored.
    #[error("the artifact directory's disk is full: {0}")]
    Full(String),
    /// Any other I/O failure.
    #[error("artifact file {path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// What failed.
        message: String,
    },
    /// A stored file does not hold the bytes its name promises (or is missing).
    #[error("artifact file {hash} is damaged: {detail}")]
    Damaged {
        /// The artifact.
        hash: ArtifactHash,
        /// What was found.
        detail: String,
    },
}

impl BlobError {
    fn io(path: &Path, e: std::io::Error) -> BlobError {
        // ENOSPC and EDQUOT: the same condition as a full database.
        if matches!(e.raw_os_error(), Some(28) | Some(122))
            || e.kind() == std::io::ErrorKind::StorageFull
        {
            return BlobError::Full(format!("{}: {e}", path.display()));
        }
        BlobError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        }
    }
}

/// The directory of artifact files, with the inline threshold and what reads found damaged.
#[derive(Debug)]
pub struct Blobs {
    dir: PathBuf,
    /// Artifacts of at most this many bytes stay in the database.
    inline_max: usize,
    metrics: Arc<Metrics>,
    /// Files found damaged since start (and not uploaded again since).
    damaged: Mutex<BTreeSet<String>>,
    /// Wall-clock milliseconds of the last write that failed for space; 0 once a write
    /// succeeded after it.
    full_since: AtomicU64,
}

/// How long after a file write failed for space readiness stays down unless a write
/// succeeds (as for the database: long enough for a balancer to notice).
const FULL_NOT_READY_MS: u64 = 30_000;

fn wall_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_millis() as u64)
}

/// Distinguishes the temporary files of concurrent uploads.
static NEXT_TEMP: AtomicU64 = AtomicU64::new(0);

/// A new temporary file in `dir`.
fn temp_in(dir: &Path) -> Result<TempFile, BlobError> {
    loop {
        let n = NEXT_TEMP.fetch_add(1, Ordering::Relaxed);
        let path = dir.join(format!("{TEMP_PREFIX}{}-{n}", std::process::id()));
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
        {
            Ok(file) => {
                return Ok(TempFile {
                    path,
                    file,
                    installed: false,
                })
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(BlobError::io(&path, e)),
        }
    }
}

impl Blobs {
    /// Opens (creating) the directory and removes the temporary files a previous run left.
    /// With `shared` (replicas on one database share the directory) only temporary files
    /// untouched for an hour are removed: another replica may be writing the others.
    pub fn open(
        dir: &Path,
        inline_max: usize,
        shared: bool,
        metrics: Arc<Metrics>,
    ) -> Result<Blobs, BlobError> {
        std::fs::create_dir_all(dir).map_err(|e| BlobError::io(dir, e))?;
        let entries = std::fs::read_dir(dir).map_err(|e| BlobError::io(dir, e))?;
        let mut removed = 0u64;
        for entry in entries.flatten() {
            let name = entry.file_name();
            if !name.to_string_lossy().starts_with(TEMP_PREFIX) {
                continue;
            }
            let stale = !shared
                || entry
                    .metadata()
                    .and_then(|m| m.modified())
                    .ok()
                    .and_then(|t| t.elapsed().ok())
                    .is_some_and(|age| age.as_secs() > 3_600);
            if stale && std::fs::remove_file(entry.path()).is_ok() {
                removed += 1;
            }
        }
        if removed > 0 {
            tracing::info!(removed, dir = %dir.display(), "removed leftover temporary artifact files");
        }
        Ok(Blobs {
            dir: dir.to_owned(),
            inline_max,
            metrics,
            damaged: Mutex::new(BTreeSet::new()),
            full_since: AtomicU64::new(0),
        })
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Artifacts of at most this many bytes stay in the database.
    pub fn inline_max(&self) -> usize {
        self.inline_max
    }

    /// Where the artifact `hash` lives.
    pub fn path_of(&self, hash: &ArtifactHash) -> PathBuf {
        self.dir.join(hash.as_str())
    }

    /// Why the directory is not ready, if it is not: damaged files found since start, or a
    /// write that failed for space in the last 30 s with no write succeeding since.
    pub fn damage(&self) -> Option<String> {
        let full = self.full_since.load(Ordering::Relaxed);
        if full != 0 && wall_ms().saturating_sub(full) < FULL_NOT_READY_MS {
            return Some(format!(
                "writes of artifact files are failing: the disk of {} is full",
                self.dir.display()
            ));
        }
        let damaged = self.lock();
        let first = damaged.iter().next()?;
        Some(format!(
            "{} artifact file(s) failed verification (first: {first}); upload them again or \
             restore them from a backup",
            damaged.len()
        ))
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeSet<String>> {
        self.damaged
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Records a file found damaged: logged, counted and reported by readiness.
    fn found_damaged(&self, hash: &ArtifactHash, detail: &str) -> BlobError {
        tracing::error!(artifact = %hash, detail, "an artifact file failed verification");
        Metrics::add(&self.metrics.artifact_files_damaged, 1);
        self.lock().insert(hash.to_string());
        BlobError::Damaged {
            hash: hash.clone(),
            detail: detail.to_owned(),
        }
    }

    /// Remembers a write that failed for space (readiness reports it).
    fn noted<T>(&self, r: Result<T, BlobError>) -> Result<T, BlobError> {
        if matches!(r, Err(BlobError::Full(_))) {
            self.full_since.store(wall_ms(), Ordering::Relaxed);
        }
        r
    }

    /// Writes `bytes` (whose hash is `hash`) as a durable file.
    pub fn write_bytes(&self, hash: &ArtifactHash, bytes: &[u8]) -> Result<(), BlobError> {
        self.noted((|| {
            let mut tmp = temp_in(&self.dir)?;
            tmp.write_all(bytes)?;
            tmp.sync()?;
            self.install(tmp, hash)
        })())
    }

    /// Renames a complete, fsynced temporary file to its hash and fsyncs the directory.
    /// Replacing an existing file is what repairs a damaged one.
    fn install(&self, mut tmp: TempFile, hash: &ArtifactHash) -> Result<(), BlobError> {
        let target = self.path_of(hash);
        std::fs::rename(&tmp.path, &target).map_err(|e| BlobError::io(&target, e))?;
        tmp.installed = true;
        drop(tmp);
        File::open(&self.dir)
            .and_then(|d| d.sync_all())
            .map_err(|e| BlobError::io(&self.dir, e))?;
        self.lock().remove(hash.as_str());
        self.full_since.store(0, Ordering::Relaxed);
        Ok(())
    }

    /// Reads a whole file and checks it hashes to its name and has `size` bytes.
    pub fn read_verified(&self, hash: &ArtifactHash, size: u64) -> Result<Vec<u8>, BlobError> {
        let path = self.path_of(hash);
        let mut file = match File::open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(self.found_damaged(hash, "the file is missing"))
            }
            Err(e) => return Err(BlobError::io(&path, e)),
        };
        let mut bytes = Vec::with_capacity(usize::try_from(size).unwrap_or(0));
        file.read_to_end(&mut bytes)
            .map_err(|e| BlobError::io(&path, e))?;
        let actual = ArtifactHash::from_digest(&Sha256::digest(&bytes).into());
        if actual != *hash || bytes.len() as u64 != size {
            return Err(
                self.found_damaged(hash, &format!("{} bytes hashing to {actual}", bytes.len()))
            );
        }
        Ok(bytes)
    }

    /// Streams a file out in chunks from a blocking thread, hashing as it goes. The last
    /// chunk is held back until the whole file has been hashed: if the bytes do not match
    /// their name (or their size) the stream ends with an error instead, so a reader never
    /// receives a complete body of wrong bytes. Stops when the receiver is dropped.
    pub fn stream(
        self: &Arc<Self>,
        hash: &ArtifactHash,
        size: u64,
    ) -> Result<tokio::sync::mpsc::Receiver<std::io::Result<Vec<u8>>>, BlobError> {
        let path = self.path_of(hash);
        let file = match File::open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(self.found_damaged(hash, "the file is missing"))
            }
            Err(e) => return Err(BlobError::io(&path, e)),
        };
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let this = self.clone();
        let hash = hash.clone();
        tokio::task::spawn_blocking(move || this.pump(file, &hash, size, &tx));
        Ok(rx)
    }

    fn pump(
        &self,
        mut file: File,
        hash: &ArtifactHash,
        size: u64,
        tx: &tokio::sync::mpsc::Sender<std::io::Result<Vec<u8>>>,
    ) {
        let mut hasher = Sha256::new();
        let mut read = 0u64;
        let mut held: Option<Vec<u8>> = None;
        let failure = loop {
            let mut chunk = vec![0u8; READ_CHUNK];
            let n = match file.read(&mut chunk) {
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => break Some(format!("read failed: {e}")),
            };
            if n == 0 {
                let actual = ArtifactHash::from_digest(&hasher.finalize_reset().into());
                if actual == *hash && read == size {
                    break None;
                }
                break Some(format!("{read} bytes hashing to {actual}"));
            }
            chunk.truncate(n);
            read += n as u64;
            if read > size {
                break Some(format!("more than the {size} bytes recorded"));
            }
            hasher.update(&chunk);
            if let Some(prev) = held.replace(chunk) {
                if tx.blocking_send(Ok(prev)).is_err() {
                    return; // the client left
                }
            }
        };
        match failure {
            None => {
                if let Some(last) = held {
                    let _ = tx.blocking_send(Ok(last));
                }
            }
            Some(detail) => {
                let e = self.found_damaged(hash, &detail);
                let _ = tx.blocking_send(Err(std::io::Error::other(e.to_string())));
            }
        }
    }
}

/// A temporary file, removed when dropped unless it was installed under its hash.
#[derive(Debug)]
struct TempFile {
    path: PathBuf,
    file: File,
    /// Renamed to its hash: nothing left to remove.
    installed: bool,
}

impl TempFile {
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), BlobError> {
        self.file
            .write_all(bytes)
            .map_err(|e| BlobError::io(&self.path, e))
    }

    fn sync(&self) -> Result<(), BlobError> {
        self.file
            .sync_all()
            .map_err(|e| BlobError::io(&self.path, e))
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        if !self.installed {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Where a [`Spill`] puts bytes once they outgrow memory.
#[derive(Debug, Clone)]
pub enum SpillTo {
    /// Nowhere: everything stays in memory (no artifact directory; the limit keeps it small).
    Memory,
    /// The artifact directory, as a durable file once over its inline threshold.
    Artifact(Arc<Blobs>),
    /// A scratch file in this directory from the first byte (an upload to be parsed, never
    /// kept): not fsynced, not hashed.
    Scratch(PathBuf),
}

/// Bytes arriving in pieces (an upload, a serialization), counted against a limit as they
/// arrive and kept in memory up to the inline threshold, then in a temporary file.
/// Synchronous: call it on a blocking thread ([`Intake`] does, for a request body).
#[derive(Debug)]
pub struct Spill {
    to: SpillTo,
    limit: u64,
    len: u64,
    buf: Vec<u8>,
    file: Option<TempFile>,
    hasher: Option<Sha256>,
    /// The error a `Write` call hit, kept so that it is reported as itself.
    failed: Option<BlobError>,
}

/// What a [`Spill`] received.
#[derive(Debug)]
pub enum Received {
    /// All of it, in memory, with its hash.
    Memory(Vec<u8>, ArtifactHash),
    /// A complete temporary file (fsynced unless scratch), with its hash (scratch: none) and
    /// size.
    File(Staged),
}

/// A complete temporary file.
#[derive(Debug)]
pub struct Staged {
    tmp: TempFile,
    blobs: Option<Arc<Blobs>>,
    /// Its hash (`None` for a scratch file).
    pub hash: Option<ArtifactHash>,
    /// Its size in bytes.
    pub size: u64,
}

impl Staged {
    /// Its temporary path (removed when this is dropped).
    pub fn path(&self) -> &Path {
        &self.tmp.path
    }

    /// Installs the file under its hash (durable once this returns).
    pub fn install(self) -> Result<ArtifactHash, BlobError> {
        let (Some(hash), Some(blobs)) = (self.hash.clone(), self.blobs.clone()) else {
            return Err(BlobError::Io {
                path: self.tmp.path.display().to_string(),
                message: "a scratch file is not an artifact".into(),
            });
        };
        blobs.noted(blobs.install(self.tmp, &hash))?;
        Ok(hash)
    }
}

impl Spill {
    /// An empty spill holding at most `limit` bytes.
    pub fn new(to: SpillTo, limit: u64) -> Spill {
        let hasher = (!matches!(to, SpillTo::Scratch(_))).then(Sha256::new);
        Spill {
            to,
            limit,
            len: 0,
            buf: Vec::new(),
            file: None,
            hasher,
            failed: None,
        }
    }

    /// Bytes received so far.
    pub fn len(&self) -> u64 {
        self.len
    }

    /// Whether nothing was received.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Appends bytes; over the limit the spill is refused (its file removed when dropped).
    pub fn push(&mut self, bytes: &[u8]) -> Result<(), BlobError> {
        self.len += bytes.len() as u64;
        if self.len > self.limit {
            return Err(BlobError::TooLarge { limit: self.limit });
        }
        if let Some(h) = &mut self.hasher {
            h.update(bytes);
        }
        self.buf.extend_from_slice(bytes);
        let spill_at = match &self.to {
            SpillTo::Memory => return Ok(()),
            SpillTo::Artifact(b) => {
                if self.file.is_some() {
                    WRITE_CHUNK
                } else {
                    b.inline_max
                }
            }
            SpillTo::Scratch(_) => WRITE_CHUNK,
        };
        if self.buf.len() > spill_at {
            let r = self.flush();
            self.noted(r)?;
        }
        Ok(())
    }

    /// Remembers a write into the artifact directory that failed for space.
    fn noted<T>(&self, r: Result<T, BlobError>) -> Result<T, BlobError> {
        match &self.to {
            SpillTo::Artifact(b) => b.noted(r),
            _ => r,
        }
    }

    fn flush(&mut self) -> Result<(), BlobError> {
        if self.file.is_none() {
            let tmp = match &self.to {
                SpillTo::Memory => return Ok(()),
                SpillTo::Artifact(b) => temp_in(&b.dir)?,
                SpillTo::Scratch(dir) => temp_in(dir)?,
            };
            self.file = Some(tmp);
        }
        if let Some(f) = &mut self.file {
            f.write_all(&self.buf)?;
            self.buf.clear();
        }
        Ok(())
    }

    /// Ends the bytes: in memory, or a complete (and, unless scratch, fsynced) file.
    pub fn finish(self) -> Result<Received, BlobError> {
        let to = self.to.clone();
        let r = self.finish_now();
        match &to {
            SpillTo::Artifact(b) => b.noted(r),
            _ => r,
        }
    }

    fn finish_now(mut self) -> Result<Received, BlobError> {
        if let Some(e) = self.failed.take() {
            return Err(e);
        }
        if matches!(self.to, SpillTo::Scratch(_)) && self.file.is_none() {
            self.flush()?;
        }
        let hash = self
            .hasher
            .take()
            .map(|h| ArtifactHash::from_digest(&h.finalize().into()));
        let Some(mut tmp) = self.file.take() else {
            let hash = hash.unwrap_or_else(|| ArtifactHash::from_digest(&[0; 32]));
            return Ok(Received::Memory(std::mem::take(&mut self.buf), hash));
        };
        tmp.write_all(&self.buf)?;
        let blobs = match &self.to {
            SpillTo::Artifact(b) => {
                tmp.sync()?;
                Some(b.clone())
            }
            SpillTo::Scratch(_) | SpillTo::Memory => None,
        };
        Ok(Received::File(Staged {
            tmp,
            blobs,
            hash,
            size: self.len,
        }))
    }
}

impl Write for Spill {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        match self.push(bytes) {
            Ok(()) => Ok(bytes.len()),
            Err(e) => {
                let io = std::io::Error::other(e.to_string());
                self.failed = Some(e);
                Err(io)
            }
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// A [`Spill`] fed from async code (a request body): pieces are gathered into
/// [`WRITE_CHUNK`]s, each hashed and written on a blocking thread; the limit is checked as
/// each piece arrives.
#[derive(Debug)]
pub struct Intake {
    spill: Option<Spill>,
    pending: Vec<u8>,
    len: u64,
    limit: u64,
}

impl Intake {
    /// An intake into `to` of at most `limit` bytes.
    pub fn new(to: SpillTo, limit: u64) -> Intake {
        Intake {
            spill: Some(Spill::new(to, limit)),
            pending: Vec::new(),
            len: 0,
            limit,
        }
    }

    /// The most bytes it takes.
    pub fn limit(&self) -> u64 {
        self.limit
    }

    /// Takes the next piece.
    pub async fn push(&mut self, piece: &[u8]) -> Result<(), BlobError> {
        self.len += piece.len() as u64;
        if self.len > self.limit {
            return Err(BlobError::TooLarge { limit: self.limit });
        }
        self.pending.extend_from_slice(piece);
        if self.pending.len() >= WRITE_CHUNK {
            self.write_pending().await?;
        }
        Ok(())
    }

    async fn write_pending(&mut self) -> Result<(), BlobError> {
        let mut spill = self.spill.take().ok_or_else(gone)?;
        let pending = std::mem::take(&mut self.pending);
        let (spill, pending, r) = tokio::task::spawn_blocking(move || {
            let r = spill.push(&pending);
            (spill, pending, r)
        })
        .await
        .map_err(|e| BlobError::Io {
            path: String::new(),
            message: format!("upload task: {e}"),
        })?;
        r?;
        self.spill = Some(spill);
        self.pending = pending;
        self.pending.clear();
        Ok(())
    }

    /// Ends the body.
    pub async fn finish(mut self) -> Result<Received, BlobError> {
        self.write_pending().await?;
        let spill = self.spill.take().ok_or_else(gone)?;
        tokio::task::spawn_blocking(move || spill.finish())
            .await
            .map_err(|e| BlobError::Io {
                path: String::new(),
                message: format!("upload task: {e}"),
            })?
    }
}

fn gone() -> BlobError {
    BlobError::Io {
        path: String::new(),
        message: "the upload failed before".into(),
    }
}
