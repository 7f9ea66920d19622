//! Runs of `opesel experiment main` kept on disk, so the paper-scale reproduction (hours of CPU
//! per run) can be produced over several sittings and committed with the command that made it.
//!
//! `DIR/run-N.json` holds a finished run: every candidate's hyperparameters, every estimator's
//! score and cost, the true value, the run's metrics, the exact command and the binary version.
//! While a run is under way each finished FQI setting (one FQI fit and the scoring of its
//! snapshots, the unit of work) is written to `DIR/run-N.partial/setting-S.json`; a later
//! sitting recomputes only the shared models (behaviour, AM, FQE's zero fit — deterministic)
//! and the settings still missing. A digest of the shared models guards the combination: a
//! binary whose numerics differ refuses to mix its results with the stored ones.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};

use ope::dataset::Convention;
use ope::neural::experiment::{
    assemble, par_map, prepare_run, run_setting, MainConfig, PhaseSeconds, RunReport, ScaleSizes,
    SettingResult,
};
use ope::neural::Speedups;

/// Format tag of the run files.
const FORMAT: &str = "opesel-experiment-main-run/1";

/// What must agree between stored results and the run being computed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunKey {
    /// Scale name.
    pub scale: String,
    /// The sizes in words ([`ope::neural::experiment::ScaleSizes::describe`]).
    pub sizes: String,
    /// Data and estimator convention.
    pub convention: Convention,
    /// Merged count-weighted rows.
    pub merge_rows: bool,
    /// Warm starts.
    pub warm_start: bool,
    /// ε of the softened evaluation policy.
    pub eps: f64,
    /// The layer counts of the FQI grid when it was restricted to part of the scale's
    /// (`--layers`); absent for the whole grid, so files of whole-grid runs read unchanged.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layers: Option<Vec<usize>>,
}

/// The sizes of a scale by its name.
pub fn scale_named(name: &str) -> Option<ScaleSizes> {
    match name {
        "paper" => Some(ScaleSizes::paper()),
        "quick" => Some(ScaleSizes::quick()),
        "smoke" => Some(ScaleSizes::smoke()),
        _ => None,
    }
}

impl RunKey {
    fn of(cfg: &MainConfig) -> Self {
        let whole = scale_named(cfg.sizes.name).map(|s| s.layers);
        RunKey {
            scale: cfg.sizes.name.to_string(),
            sizes: cfg.sizes.describe(),
            convention: cfg.convention,
            merge_rows: cfg.speedups.merge_rows,
            warm_start: cfg.speedups.warm_start,
            eps: cfg.eps,
            layers: (whole.as_ref() != Some(&cfg.sizes.layers)).then(|| cfg.sizes.layers.clone()),
        }
    }

    /// The sizes the run was computed at, as this binary defines its scale (restricted as the
    /// key says); an error when they are not the sizes the file states.
    pub fn sizes(&self, run: usize) -> anyhow::Result<ScaleSizes> {
        let Some(mut sizes) = scale_named(&self.scale) else {
            bail!("run {run} has an unknown scale {:?}", self.scale);
        };
        if let Some(layers) = &self.layers {
            sizes = sizes
                .restricted_to_layers(layers)
                .map_err(|e| anyhow::anyhow!("run {run}: {e}"))?;
        }
        if sizes.describe() != self.sizes {
            bail!(
                "run {run} was computed at other sizes than this binary's {:?} scale: {}",
                self.scale,
                self.sizes
            );
        }
        Ok(sizes)
    }
}

/// Where and by what a result was computed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// The command line that computed it.
    pub command: String,
    /// The binary's version.
    pub version: String,
    /// `git rev-parse HEAD` of the working directory when it ran, if any (not necessarily the
    /// source of the binary: see `build_commit`).
    pub source_commit: Option<String>,
    /// The commit the binary was built from, when it was built in a git checkout (absent from
    /// files written before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub build_commit: Option<String>,
    /// Threads of the computation.
    pub threads: usize,
    /// The clock of every `seconds` figure.
    pub clock: String,
    /// Digest of the run's shared models (hex).
    pub shared_models: String,
}

/// One finished FQI setting of an unfinished run.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct PartialFile {
    format: String,
    key: RunKey,
    run: usize,
    index: usize,
    provenance: Provenance,
    result: SettingResult,
}

/// A finished run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunFile {
    /// [`FORMAT`].
    pub format: String,
    /// The settings it was computed with.
    pub key: RunKey,
    /// Replication index.
    pub run: usize,
    /// How it was computed (the sitting that finished it).
    pub provenance: Provenance,
    /// Phase costs.
    pub seconds: PhaseSeconds,
    /// Every FQI setting's candidates, canonical order.
    pub settings: Vec<SettingResult>,
    /// The run's metrics as printed (recomputed from `settings` when read).
    pub report: serde_json::Value,
}

impl RunFile {
    /// The run's metrics, recomputed from its candidates.
    pub fn report(&self, sizes: &ope::neural::experiment::ScaleSizes) -> anyhow::Result<RunReport> {
        Ok(assemble(self.run, sizes, &self.settings, self.seconds)?)
    }
}

/// A run computed now.
pub struct ComputedRun {
    /// Digest of its shared models.
    pub fingerprint: u64,
    /// Its settings' results.
    pub settings: Vec<SettingResult>,
    /// Phase costs.
    pub seconds: PhaseSeconds,
    /// Its metrics.
    pub report: RunReport,
}

/// Seconds of CPU time of the calling thread (NaN where procfs cannot tell).
fn thread_cpu_seconds() -> f64 {
    opesel_worker::cputime::thread_cpu_time().map_or(f64::NAN, |d| d.as_secs_f64())
}

/// The convention's CLI name.
pub fn convention_name(c: Convention) -> &'static str {
    match c {
        Convention::TangWiens2021 => "tang-wiens-2021",
        Convention::Native => "native",
    }
}

/// The speed-ups in words.
pub fn speedups_name(s: &Speedups) -> String {
    match (s.merge_rows, s.warm_start) {
        (false, false) => "per-row fits (the paper's procedure)".into(),
        (true, false) => "merged rows".into(),
        (false, true) => "warm starts".into(),
        (true, true) => "merged rows + warm starts".into(),
    }
}

/// Computes run `run`: the shared models, then every FQI setting that `done` lacks, the most
/// expensive first, spread over `cfg.threads` threads; `check` sees the shared models' digest
/// before any setting is computed, `save` each setting as soon as it is finished.
pub fn compute_run(
    run: usize,
    cfg: &MainConfig,
    mut done: Vec<Option<SettingResult>>,
    check: impl FnOnce(u64) -> anyhow::Result<()>,
    save: impl Fn(usize, &SettingResult) -> anyhow::Result<()> + Sync,
) -> anyhow::Result<ComputedRun> {
    let settings = cfg.sizes.fqi_settings();
    done.resize(settings.len(), None);
    let ctx = prepare_run(run, cfg).with_context(|| format!("run {run}: shared models"))?;
    check(ctx.fingerprint())?;
    let mut todo: Vec<usize> = (0..settings.len()).filter(|&i| done[i].is_none()).collect();
    // Longest first: a dense 2 × 1000 fit started last would leave the other threads idle.
    let cost = |i: &usize| {
        let s = settings[*i];
        (s.units * s.units * s.layers, std::cmp::Reverse(*i))
    };
    todo.sort_by_key(|i| std::cmp::Reverse(cost(i)));
    let fresh = par_map(&todo, cfg.threads, |&i| -> anyhow::Result<SettingResult> {
        let t = std::time::Instant::now();
        let r = run_setting(&ctx, cfg, i, &thread_cpu_seconds)
            .with_context(|| format!("run {run}: FQI setting {i}"))?;
        save(i, &r)?;
        let s = settings[i];
        eprintln!(
            "run {run}: setting {i} ({} × {}, lr {}) done in {:.0} s wall, {:.0} CPU-s",
            s.layers,
            s.units,
            s.learning_rate,
            t.elapsed().as_secs_f64(),
            r.fqi_seconds
                + r.truth_seconds
                + r.candidates.iter().flat_map(|c| &c.seconds).sum::<f64>()
        );
        Ok(r)
    });
    for (i, r) in todo.into_iter().zip(fresh) {
        done[i] = Some(r?);
    }
    let settings: Vec<SettingResult> = done.into_iter().flatten().collect();
    let seconds = PhaseSeconds::of(&ctx, &settings);
    let report = assemble(run, &cfg.sizes, &settings, seconds)?;
    Ok(ComputedRun {
        fingerprint: ctx.fingerprint(),
        settings,
        seconds,
        report,
    })
}

/// The directory of kept runs.
pub struct RunStore {
    dir: PathBuf,
    key: RunKey,
    command: String,
}

/// Writes `bytes` to `path` through a temporary file and a rename, so a reader (or a later
/// sitting after a crash) sees the old file or the new one, never half of one.
fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> anyhow::Result<T> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("{} is not a run file", path.display()))
}

fn source_commit() -> Option<String> {
    let out = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

impl RunStore {
    /// Opens (creating) the directory for runs of `cfg`.
    pub fn open(dir: &Path, cfg: &MainConfig) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the output directory {}", dir.display()))?;
        let command = std::iter::once("opesel".to_string())
            .chain(std::env::args().skip(1))
            .collect::<Vec<_>>()
            .join(" ");
        Ok(RunStore {
            dir: dir.to_path_buf(),
            key: RunKey::of(cfg),
            command,
        })
    }

    fn run_path(&self, run: usize) -> PathBuf {
        self.dir.join(format!("run-{run}.json"))
    }

    fn partial_dir(&self, run: usize) -> PathBuf {
        self.dir.join(format!("run-{run}.partial"))
    }

    fn provenance(&self, cfg: &MainConfig, fingerprint: u64) -> Provenance {
        Provenance {
            command: self.command.clone(),
            version: env!("CARGO_PKG_VERSION").to_string(),
            source_commit: source_commit(),
            build_commit: option_env!("OPESEL_BUILD_COMMIT").map(str::to_string),
            threads: cfg.threads,
            clock: "thread CPU seconds".into(),
            shared_models: format!("{fingerprint:016x}"),
        }
    }

    /// Run `run`: read if kept, otherwise computed (resuming its finished settings) and kept.
    pub fn run(&self, run: usize, cfg: &MainConfig) -> anyhow::Result<RunReport> {
        let path = self.run_path(run);
        if path.exists() {
            let file: RunFile = read_json(&path)?;
            if file.key != self.key || file.run != run {
                bail!(
                    "{} was computed with other settings ({:?}); use another --out directory",
                    path.display(),
                    file.key
                );
            }
            eprintln!("run {run}: kept in {}, not recomputed", path.display());
            return file.report(&cfg.sizes);
        }
        let partial = self.partial_dir(run);
        let n = cfg.sizes.fqi_settings().len();
        let mut done: Vec<Option<SettingResult>> = vec![None; n];
        let mut digests = Vec::new();
        if partial.exists() {
            for (i, slot) in done.iter_mut().enumerate() {
                let p = partial.join(format!("setting-{i:02}.json"));
                if !p.exists() {
                    continue;
                }
                let f: PartialFile = read_json(&p)?;
                if f.key != self.key || f.run != run || f.index != i || f.format != FORMAT {
                    bail!(
                        "{} belongs to another computation; remove {} to start run {run} afresh",
                        p.display(),
                        partial.display()
                    );
                }
                digests.push((p, f.provenance.shared_models.clone()));
                *slot = Some(f.result);
            }
            eprintln!(
                "run {run}: resuming, {} of {n} FQI settings kept in {}",
                digests.len(),
                partial.display()
            );
        }
        std::fs::create_dir_all(&partial)
            .with_context(|| format!("cannot create {}", partial.display()))?;
        let check = |fingerprint: u64| -> anyhow::Result<()> {
            let want = format!("{fingerprint:016x}");
            for (p, d) in &digests {
                if *d != want {
                    bail!(
                        "{} was computed with other shared models (digest {d}, now {want}): the \
                         numerics changed since; remove {} to recompute run {run}",
                        p.display(),
                        partial.display()
                    );
                }
            }
            Ok(())
        };
        let fingerprint = std::sync::OnceLock::new();
        let save = |i: usize, r: &SettingResult| -> anyhow::Result<()> {
            let fp = fingerprint.get().copied().unwrap_or_default();
            let f = PartialFile {
                format: FORMAT.into(),
                key: self.key.clone(),
                run,
                index: i,
                provenance: self.provenance(cfg, fp),
                result: r.clone(),
            };
            write_atomic(
                &partial.join(format!("setting-{i:02}.json")),
                &serde_json::to_vec_pretty(&f)?,
            )
        };
        let computed = compute_run(
            run,
            cfg,
            done,
            |fp| {
                let _ = fingerprint.set(fp);
                check(fp)
            },
            save,
        )?;
        let file = RunFile {
            format: FORMAT.into(),
            key: self.key.clone(),
            run,
            provenance: self.provenance(cfg, computed.fingerprint),
            seconds: computed.seconds,
            settings: computed.settings,
            report: serde_json::to_value(&computed.report)?,
        };
        write_atomic(&path, &serde_json::to_vec_pretty(&file)?)?;
        std::fs::remove_dir_all(&partial)
            .with_context(|| format!("cannot remove {}", partial.display()))?;
        Ok(computed.report)
    }
}

/// One kept run file (`run-N.json`), its format checked.
pub fn load_run(path: &Path) -> anyhow::Result<RunFile> {
    let f: RunFile = read_json(path)?;
    if f.format != FORMAT {
        bail!(
            "{} has format {:?}, expected {FORMAT}",
            path.display(),
            f.format
        );
    }
    Ok(f)
}

/// Every `run-N.json` of a directory, by run index; all of one key.
pub fn load_runs(dir: &Path) -> anyhow::Result<Vec<RunFile>> {
    let mut runs = Vec::new();
    let entries = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read the directory {}", dir.display()))?;
    for e in entries {
        let path = e?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.starts_with("run-") && name.ends_with(".json") {
            runs.push(load_run(&path)?);
        }
    }
    if runs.is_empty() {
        bail!("{} holds no run-N.json files", dir.display());
    }
    runs.sort_by_key(|r| r.run);
    let key = runs[0].key.clone();
    if let Some(other) = runs.iter().find(|r| r.key != key) {
        bail!(
            "runs {} and {} of {} were computed with different settings",
            runs[0].run,
            other.run,
            dir.display()
        );
    }
    Ok(runs)
}
