//! The opesel worker: claims jobs from the coordinator, runs `ope` kernels, reports results.
