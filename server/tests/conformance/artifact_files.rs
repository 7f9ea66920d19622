//! Artifact files on both backends: an artifact above the inline threshold is a file named
//! by its hash (SQLite: beside the database; PostgreSQL: in `--artifact-dir`), read back
//! byte-identical after a restart, and a file whose bytes no longer match its name is
//! refused (never returned as the artifact), counted and reported by readiness.

use std::sync::atomic::Ordering;

use opesel_server::coordinator::sha256_hex;
use opesel_server::store::StoreError;
use opesel_testkit::fixtures::simulated_dataset;

use crate::conformance;

conformance! {
    async fn artifact_files_round_trip_survive_a_restart_and_are_verified(h: Harness) {
        let dir = h.use_artifact_files(1024).await;
        let bytes: Vec<u8> = (0..200_000u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
        let hash = sha256_hex(&bytes);
        let info = h.c.put_artifact(hash.clone(), bytes.clone()).await.expect("stored");
        assert!(info.created);
        assert_eq!(info.bytes, bytes.len() as u64);
        let path = dir.join(hash.as_str());
        assert!(std::fs::read(&path).expect("the artifact's file") == bytes);
        let small = sha256_hex(b"small");
        h.c.put_artifact(small.clone(), b"small".to_vec()).await.expect("stored");
        assert!(!dir.join(small.as_str()).exists(), "a small artifact stays in the database");
        // A dataset above the threshold is a file too, read whole by the coordinator.
        let dataset = simulated_dataset(50, 3);
        let id = dataset.info.id.clone();
        let canonical = dataset.bytes.clone();
        h.c.put_dataset(dataset).await.expect("dataset");
        assert!(dir.join(id.as_str()).exists());
        assert!(h.c.dataset_stats(id.clone()).await.expect("stats").is_some());

        h.restart().await;
        let back = h.c.get_artifact(hash.clone()).await.expect("read").expect("present");
        assert!(back == bytes, "read back different bytes after a restart");
        assert_eq!(h.c.get_artifact(small).await.unwrap().unwrap(), b"small");
        assert_eq!(h.c.get_artifact(id.clone()).await.unwrap().unwrap(), canonical);
        let again = h.c.put_artifact(hash.clone(), bytes.clone()).await.expect("idempotent");
        assert!(!again.created);
        h.c.ready().await.expect("ready");

        // One flipped byte: refused, counted, and the coordinator is not ready.
        let mut damaged = bytes.clone();
        damaged[100_000] ^= 0x40;
        std::fs::write(&path, &damaged).unwrap();
        let read = h.c.get_artifact(hash.clone()).await;
        assert!(matches!(read, Err(StoreError::Corrupt(_))), "{read:?}");
        assert_eq!(h.c.metrics.artifact_files_damaged.load(Ordering::Relaxed), 1);
        assert!(h.c.ready().await.is_err(), "ready with a damaged artifact file");
        // Stored again, the file is replaced and the coordinator ready.
        h.c.put_artifact(hash.clone(), bytes.clone()).await.expect("stored again");
        assert!(h.c.get_artifact(hash).await.unwrap().unwrap() == bytes);
        h.c.ready().await.expect("ready once repaired");
    }
}
