//! Datasets parsed once per worker: the JSON a job's spec names is fetched and parsed by the
//! first job that needs it, and every later job on this worker gets the parsed form.
//!
//! Two tiers, looked up in this order:
//!
//! 1. **memory** ([`memory::MemoryTier`]): the parsed datasets of recent jobs, least recently
//!    used evicted first, bounded by an estimate of their bytes
//!    ([`WorkerConfig::dataset_memory_bytes`](crate::WorkerConfig), 1 GiB by default: a
//!    million steps of 48 features take about 0.3 GB);
//! 2. **disk**: `datasets/<sha256>.v1.bin` in the cache directory, the compact binary form of
//!    [`binary`], written after the first parse and read (checksum, layout, artifact name and
//!    [`Dataset::validate`] checked) in a fraction of the JSON parse's time. It survives
//!    restarts and is shared by every worker process on the cache directory.
//!
//! On a miss in both the JSON is fetched (from the coordinator unless the artifact cache
//! already holds it), parsed and validated, written to disk and kept in memory. The JSON itself
//! is not kept in the artifact cache: the binary file replaces it, and a file that fails its
//! checks (truncated, corrupted, written by another layout) is removed, counted and rebuilt by
//! fetching and parsing again.
//!
//! Concurrency: loads of one dataset on one worker are serialised, so two jobs that start
//! together parse it once. Worker processes sharing a directory may both parse a dataset they
//! both miss; each writes a temporary file and renames it into place, so a reader only ever
//! sees a whole file (of identical content).

pub mod binary;
pub mod memory;

use std::collections::HashMap;
use std::fs;
use std::future::Future;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use ope::dataset::Dataset;
use opesel_protocol::ArtifactHash;

use crate::cache::{io_error, write_atomically_with, CacheError};
use crate::cputime::Stopwatch;
use crate::JobError;

/// Where a load found its dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Source {
    /// Fetched and parsed from the JSON (then written to disk).
    Parsed,
    /// Read from the binary file on disk.
    Disk,
    /// Already parsed in memory.
    Memory,
}

impl Source {
    /// The metrics label.
    pub fn as_str(self) -> &'static str {
        match self {
            Source::Parsed => "parse",
            Source::Disk => "disk",
            Source::Memory => "memory",
        }
    }
}

/// One dataset load.
#[derive(Debug, Clone)]
pub struct Loaded {
    /// The validated dataset.
    pub dataset: Arc<Dataset>,
    /// Where it came from.
    pub source: Source,
    /// A binary file on disk failed its checks and was removed during this load.
    pub rejected: bool,
    /// Wall seconds of the load (waiting for another job's load of the same dataset
    /// included).
    pub seconds: f64,
    /// CPU seconds of the threads that read, parsed, decoded and wrote it.
    pub cpu_seconds: f64,
}

struct Inner {
    dir: PathBuf,
    tmp: PathBuf,
    memory: Mutex<memory::MemoryTier>,
    /// One lock per dataset being loaded, so concurrent jobs load it once.
    loading: Mutex<HashMap<ArtifactHash, Arc<tokio::sync::Mutex<()>>>>,
}

/// The dataset cache of one worker (cheap to clone: clones share it).
#[derive(Clone)]
pub struct DatasetCache {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for DatasetCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatasetCache")
            .field("dir", &self.inner.dir)
            .finish_non_exhaustive()
    }
}

/// What the disk tier had.
enum OnDisk {
    Found(Dataset),
    Missing,
    /// A file was there but failed its checks (and was removed).
    Rejected(String),
}

impl DatasetCache {
    /// Opens (creating if needed) the cache under `root`, keeping at most `memory_budget`
    /// estimated bytes of parsed datasets in memory.
    pub fn open(root: &Path, memory_budget: u64) -> Result<Self, CacheError> {
        let dir = root.join("datasets");
        let tmp = root.join("tmp");
        for d in [&dir, &tmp] {
            fs::create_dir_all(d).map_err(|source| io_error(d, source))?;
        }
        Ok(Self {
            inner: Arc::new(Inner {
                dir,
                tmp,
                memory: Mutex::new(memory::MemoryTier::new(memory_budget)),
                loading: Mutex::new(HashMap::new()),
            }),
        })
    }

    /// The binary file of `hash`.
    pub fn path(&self, hash: &ArtifactHash) -> PathBuf {
        self.inner
            .dir
            .join(format!("{hash}.v{}.bin", binary::LAYOUT_VERSION))
    }

    /// The dataset of `hash`, from memory, disk or (calling `fetch` for its JSON bytes) a
    /// parse, in that order; see the module docs. A dataset that does not parse is the job's
    /// invalid input, as before there was a cache.
    pub async fn load<F, Fut>(&self, hash: &ArtifactHash, fetch: F) -> Result<Loaded, JobError>
    where
        F: FnOnce() -> Fut,
        Fut: Future<Output = Result<Vec<u8>, JobError>>,
    {
        let started = Instant::now();
        let gate = {
            let mut loading = lock(&self.inner.loading);
            Arc::clone(loading.entry(hash.clone()).or_default())
        };
        let guard = gate.lock().await;
        let result = self.load_locked(hash, fetch, started).await;
        drop(guard);
        // Forget the gate once nobody else holds it (the map's reference and ours remain).
        let mut loading = lock(&self.inner.loading);
        if Arc::strong_count(&gate) == 2 {
            loading.remove(hash);
        }
        result
    }

    async fn load_locked<F, Fut>(
        &self,
        hash: &ArtifactHash,
        fetch: F,
        started: Instant,
    ) -> Result<Loaded, JobError>
    where
        F: FnOnce() -> Fut,
        Fut: Future<Output = Result<Vec<u8>, JobError>>,
    {
        let done = |dataset, source, rejected, cpu_seconds| Loaded {
            dataset,
            source,
            rejected,
            seconds: started.elapsed().as_secs_f64(),
            cpu_seconds,
        };
        if let Some(dataset) = lock(&self.inner.memory).get(hash) {
            return Ok(done(dataset, Source::Memory, false, 0.0));
        }
        let (this, key) = (self.clone(), hash.clone());
        let (on_disk, disk_cpu) = blocking(move || {
            let watch = Stopwatch::start();
            let found = this.read_disk(&key);
            (found, watch.stop().cpu_seconds)
        })
        .await?;
        let rejected = match on_disk {
            OnDisk::Found(dataset) => {
                let dataset = Arc::new(dataset);
                self.remember(hash, &dataset);
                return Ok(done(dataset, Source::Disk, false, disk_cpu));
            }
            OnDisk::Missing => false,
            OnDisk::Rejected(reason) => {
                tracing::warn!(%hash, %reason, "rebuilding a cached binary dataset");
                true
            }
        };
        let bytes = fetch().await?;
        let (this, key) = (self.clone(), hash.clone());
        let (parsed, parse_cpu) = blocking(move || {
            let watch = Stopwatch::start();
            let parsed = Dataset::from_json_slice(&bytes);
            drop(bytes);
            if let Ok(dataset) = &parsed {
                if let Err(err) = this.write_disk(&key, dataset) {
                    tracing::warn!(hash = %key, %err, "cannot cache a parsed dataset on disk; continuing without");
                }
            }
            (parsed, watch.stop().cpu_seconds)
        })
        .await?;
        let dataset =
            Arc::new(parsed.map_err(|e| JobError::InvalidInput(format!("dataset {hash}: {e}")))?);
        self.remember(hash, &dataset);
        Ok(done(
            dataset,
            Source::Parsed,
            rejected,
            disk_cpu + parse_cpu,
        ))
    }

    fn remember(&self, hash: &ArtifactHash, dataset: &Arc<Dataset>) {
        lock(&self.inner.memory).insert(hash.clone(), Arc::clone(dataset));
    }

    /// Reads and checks the binary file of `hash`; a file that fails a check is removed.
    fn read_disk(&self, hash: &ArtifactHash) -> OnDisk {
        let path = self.path(hash);
        let bytes = match fs::read(&path) {
            Ok(bytes) => bytes,
            Err(err) if err.kind() == std::io::ErrorKind::NotFound => return OnDisk::Missing,
            Err(err) => return OnDisk::Rejected(format!("unreadable: {err}")),
        };
        let checked = binary::decode(&bytes, hash)
            .map_err(|e| e.to_string())
            .and_then(|d| match d.validate() {
                Ok(()) => Ok(d),
                Err(e) => Err(format!("decoded dataset is invalid: {e}")),
            });
        match checked {
            Ok(dataset) => OnDisk::Found(dataset),
            Err(reason) => {
                match fs::remove_file(&path) {
                    Ok(()) => {}
                    Err(err) if err.kind() == std::io::ErrorKind::NotFound => {}
                    Err(err) => {
                        tracing::warn!(%err, path = %path.display(), "cannot remove a rejected binary dataset")
                    }
                }
                OnDisk::Rejected(reason)
            }
        }
    }

    /// Writes the binary file of `hash` (temporary file, fsync, rename).
    fn write_disk(&self, hash: &ArtifactHash, dataset: &Dataset) -> Result<(), CacheError> {
        let dest = self.path(hash);
        write_atomically_with(&self.inner.tmp, &dest, |file| {
            binary::encode(dataset, hash, BufWriter::with_capacity(1 << 20, file))
        })
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic while holding these locks leaves plain data behind, still consistent.
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, JobError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| JobError::Internal(format!("dataset cache task failed: {e}")))
}

#[cfg(test)]
mod tests;
