//! The runtime that serves requests, and why its threads run one nice step below the writer.
//!
//! Every write goes through one serial path: the writer thread and the SQLite connection's
//! thread, which hand each statement back and forth (`store::sqlite::writer`). Under load that
//! path is the coordinator's throughput limit, and each hand-over waits until the woken thread
//! gets a core. When the request threads (HTTP parsing, JSON, auth) run at the same priority,
//! a woken writer often waits behind them although the box has idle time overall. Lowering the
//! request threads by a couple of nice steps lets the scheduler run the writer path as soon as
//! it wakes, while the request threads keep most of their share against other processes (nice
//! +2 is a weight of 0.64 against 1). A thread may always lower its own priority, so this needs
//! no privilege.
//!
//! The writer and connection threads are created by whichever thread opens the store, and
//! inherit its priority: open the store from the thread that drives the runtime (`block_on`,
//! as `opesel server` does), not from one of the request threads.

use std::io;

/// Nice steps the request threads run below the writer by default.
pub const DEFAULT_REQUEST_THREAD_NICE: i32 = 2;

/// A multi-threaded runtime whose worker threads lower their own priority by `nice` steps
/// (0 keeps them at the process's priority).
pub fn request_runtime(nice: i32) -> io::Result<tokio::runtime::Runtime> {
    let mut builder = tokio::runtime::Builder::new_multi_thread();
    builder.enable_all();
    if nice > 0 {
        builder.on_thread_start(move || {
            if let Err(e) = lower_current_thread_priority(nice) {
                // Harmless: the threads just keep the writer's priority.
                tracing::debug!(error = %e, "cannot lower a request thread's priority");
            }
        });
    }
    builder.build()
}

/// Lowers the calling thread's scheduling priority by `steps` nice levels.
#[cfg(target_os = "linux")]
pub fn lower_current_thread_priority(steps: i32) -> io::Result<()> {
    // On Linux, PRIO_PROCESS with a thread id applies to that thread alone.
    let tid = Some(rustix::thread::gettid());
    let current = rustix::process::getpriority_process(tid)?;
    rustix::process::setpriority_process(tid, (current + steps).min(19))?;
    Ok(())
}

/// Lowers the calling thread's scheduling priority (not supported here: a no-op).
#[cfg(not(target_os = "linux"))]
pub fn lower_current_thread_priority(_steps: i32) -> io::Result<()> {
    Ok(())
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    fn own_priority() -> i32 {
        rustix::process::getpriority_process(Some(rustix::thread::gettid())).unwrap()
    }

    /// The priority of a task's thread on `rt`.
    fn worker_priority(rt: &tokio::runtime::Runtime) -> i32 {
        rt.block_on(async { tokio::spawn(async { own_priority() }).await })
            .unwrap()
    }

    #[test]
    fn request_threads_run_below_the_thread_that_built_the_runtime() {
        let base = own_priority();
        assert_eq!(
            worker_priority(&request_runtime(2).unwrap()),
            (base + 2).min(19)
        );
        // The thread that drives the runtime keeps its priority.
        assert_eq!(own_priority(), base);
        assert_eq!(worker_priority(&request_runtime(0).unwrap()), base);
    }
}
