use std::sync::atomic::{AtomicUsize, Ordering};

use ope::dataset::{Episode, EpisodeEnd, Step};

use super::*;
use crate::cache::artifact_hash;

/// A seeded dataset of `episodes` episodes of 1 to 8 steps, 5 features, logged propensities.
fn dataset(seed: u64, episodes: usize) -> Dataset {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    Dataset {
        schema_version: ope::dataset::SCHEMA_VERSION,
        feature_dim: 5,
        n_actions: 3,
        gamma: 0.95,
        n_states: None,
        feature_names: (0..5).map(|i| format!("f{i}")).collect(),
        episodes: (0..episodes)
            .map(|e| {
                let len = 1 + (next() % 8) as usize;
                Episode {
                    id: e as u64,
                    end: EpisodeEnd::Terminated,
                    steps: (0..len)
                        .map(|_| Step {
                            features: (0..5)
                                .map(|_| (next() % 20_001) as f32 / 1_000.0 - 10.0)
                                .collect(),
                            state: None,
                            action: Some((next() % 3) as u32),
                            reward: (next() % 3) as f64 - 1.0,
                            propensity: Some(1.0 / 3.0),
                        })
                        .collect(),
                }
            })
            .collect(),
    }
}

/// A fetch that counts its calls and returns `json`.
fn counting<'a>(
    json: &'a [u8],
    calls: &'a AtomicUsize,
) -> impl FnOnce() -> std::future::Ready<Result<Vec<u8>, JobError>> + 'a {
    move || {
        calls.fetch_add(1, Ordering::SeqCst);
        std::future::ready(Ok(json.to_vec()))
    }
}

const BUDGET: u64 = 1 << 30;

#[tokio::test]
async fn parsed_once_then_served_from_memory_then_from_disk_bit_identically() {
    let dir = tempfile::tempdir().unwrap();
    let original = dataset(1, 300);
    let json = original.to_json_vec();
    let hash = artifact_hash(&json);
    let calls = AtomicUsize::new(0);

    let cache = DatasetCache::open(dir.path(), BUDGET).unwrap();
    let first = cache.load(&hash, counting(&json, &calls)).await.unwrap();
    assert_eq!((first.source, first.rejected), (Source::Parsed, false));
    assert!(cache.path(&hash).exists());
    let second = cache.load(&hash, counting(&json, &calls)).await.unwrap();
    assert_eq!(second.source, Source::Memory);
    assert!(Arc::ptr_eq(&first.dataset, &second.dataset));

    // Another worker on the same directory (or this one after a restart) reads the file.
    let other = DatasetCache::open(dir.path(), BUDGET).unwrap();
    let third = other.load(&hash, counting(&json, &calls)).await.unwrap();
    assert_eq!(third.source, Source::Disk);
    assert_eq!(calls.load(Ordering::SeqCst), 1, "fetched and parsed once");
    // Bit for bit what the JSON parse gives (the canonical JSON writer is exact, so equal
    // bytes mean equal bit patterns, signed zeros included).
    assert_eq!(third.dataset.to_json_vec(), json);
    assert_eq!(*third.dataset, Dataset::from_json_slice(&json).unwrap());
    // The JSON is not kept beside the binary form.
    assert!(!dir.path().join("artifacts").join(hash.as_str()).exists());
    assert_eq!(fs::read_dir(dir.path().join("tmp")).unwrap().count(), 0);
}

#[tokio::test]
async fn a_corrupt_or_truncated_file_is_detected_removed_and_rebuilt() {
    let dir = tempfile::tempdir().unwrap();
    let json = dataset(2, 200).to_json_vec();
    let hash = artifact_hash(&json);
    let calls = AtomicUsize::new(0);
    let cache = DatasetCache::open(dir.path(), BUDGET).unwrap();
    cache.load(&hash, counting(&json, &calls)).await.unwrap();
    let path = cache.path(&hash);
    let good = fs::read(&path).unwrap();

    let flipped = {
        let mut b = good.clone();
        let mid = b.len() / 2;
        b[mid] ^= 0x01;
        b
    };
    let truncated = good[..good.len() - 100].to_vec();
    for (what, bad) in [
        ("flipped", flipped),
        ("truncated", truncated),
        ("empty", vec![]),
    ] {
        fs::write(&path, &bad).unwrap();
        // A fresh cache: nothing in memory, so the disk copy is read.
        let fresh = DatasetCache::open(dir.path(), BUDGET).unwrap();
        let before = calls.load(Ordering::SeqCst);
        let loaded = fresh.load(&hash, counting(&json, &calls)).await.unwrap();
        assert_eq!(
            (loaded.source, loaded.rejected),
            (Source::Parsed, true),
            "{what}"
        );
        assert_eq!(
            calls.load(Ordering::SeqCst),
            before + 1,
            "{what}: re-fetched"
        );
        assert_eq!(loaded.dataset.to_json_vec(), json, "{what}");
        // Rebuilt: the file is whole again and serves the next worker.
        assert_eq!(fs::read(&path).unwrap(), good, "{what}");
        let next = DatasetCache::open(dir.path(), BUDGET).unwrap();
        let again = next.load(&hash, counting(&json, &calls)).await.unwrap();
        assert_eq!(again.source, Source::Disk, "{what}");
    }
}

#[tokio::test]
async fn concurrent_jobs_on_one_dataset_parse_it_once() {
    let dir = tempfile::tempdir().unwrap();
    let json = dataset(3, 500).to_json_vec();
    let hash = artifact_hash(&json);
    let calls = Arc::new(AtomicUsize::new(0));
    let cache = DatasetCache::open(dir.path(), BUDGET).unwrap();
    let mut tasks = Vec::new();
    for _ in 0..4 {
        let (cache, hash, json, calls) = (cache.clone(), hash.clone(), json.clone(), calls.clone());
        tasks.push(tokio::spawn(async move {
            cache
                .load(&hash, move || async move {
                    calls.fetch_add(1, Ordering::SeqCst);
                    // Slow enough that the other loads arrive while this one runs.
                    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                    Ok(json)
                })
                .await
                .unwrap()
                .source
        }));
    }
    let mut sources = Vec::new();
    for t in tasks {
        sources.push(t.await.unwrap());
    }
    assert_eq!(calls.load(Ordering::SeqCst), 1);
    assert_eq!(sources.iter().filter(|s| **s == Source::Parsed).count(), 1);
    assert!(lock(&cache.inner.loading).is_empty());
}

#[tokio::test]
async fn without_memory_every_later_load_reads_the_disk() {
    let dir = tempfile::tempdir().unwrap();
    let json = dataset(4, 50).to_json_vec();
    let hash = artifact_hash(&json);
    let calls = AtomicUsize::new(0);
    let cache = DatasetCache::open(dir.path(), 0).unwrap();
    let sources = [
        cache
            .load(&hash, counting(&json, &calls))
            .await
            .unwrap()
            .source,
        cache
            .load(&hash, counting(&json, &calls))
            .await
            .unwrap()
            .source,
    ];
    assert_eq!(sources, [Source::Parsed, Source::Disk]);
}

#[tokio::test]
async fn a_dataset_that_does_not_parse_is_invalid_input_and_nothing_is_cached() {
    let dir = tempfile::tempdir().unwrap();
    let mut broken = dataset(5, 3);
    broken.episodes[1].steps[0].action = Some(9);
    let json = broken.to_json_vec();
    let hash = artifact_hash(&json);
    let calls = AtomicUsize::new(0);
    let cache = DatasetCache::open(dir.path(), BUDGET).unwrap();
    let err = cache
        .load(&hash, counting(&json, &calls))
        .await
        .unwrap_err();
    assert!(matches!(err, JobError::InvalidInput(_)), "{err}");
    assert!(
        err.to_string().contains("step 0: action 9 is out of range"),
        "{err}"
    );
    assert!(!cache.path(&hash).exists());
    // A fetch failure is passed through as it is.
    let err = cache
        .load(&hash, || async {
            Err(JobError::Internal("offline".into()))
        })
        .await
        .unwrap_err();
    assert!(matches!(err, JobError::Internal(_)), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_workers_sharing_a_directory_both_write_and_leave_one_whole_file() {
    let dir = tempfile::tempdir().unwrap();
    let json = dataset(6, 2_000).to_json_vec();
    let hash = artifact_hash(&json);
    // Two caches on one directory: what two worker processes on one machine share.
    let (a, b) = (
        DatasetCache::open(dir.path(), BUDGET).unwrap(),
        DatasetCache::open(dir.path(), BUDGET).unwrap(),
    );
    let load = |cache: DatasetCache| {
        let (hash, json) = (hash.clone(), json.clone());
        tokio::spawn(async move {
            cache
                .load(&hash, move || async move { Ok(json) })
                .await
                .unwrap()
        })
    };
    let (la, lb) = (load(a), load(b));
    let (la, lb) = (la.await.unwrap(), lb.await.unwrap());
    // Neither saw the other's file half-written: both parsed, or one read the other's file.
    assert!(la.source != Source::Memory && lb.source != Source::Memory);
    assert!(!la.rejected && !lb.rejected);
    assert_eq!(la.dataset, lb.dataset);
    let fresh = DatasetCache::open(dir.path(), BUDGET).unwrap();
    let read = fresh
        .load(&hash, || async {
            Err(JobError::Internal("must not fetch".into()))
        })
        .await
        .unwrap();
    assert_eq!(read.source, Source::Disk);
    assert_eq!(read.dataset.to_json_vec(), json);
    assert_eq!(fs::read_dir(dir.path().join("tmp")).unwrap().count(), 0);
    assert_eq!(
        fs::read_dir(dir.path().join("datasets")).unwrap().count(),
        1
    );
}
