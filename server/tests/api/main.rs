//! In-process tests of the coordinator over real HTTP on 127.0.0.1:0, each with a fresh SQLite
//! file and a fake clock (no sleeps: time moves only when a test says so).

mod helpers;

mod artifact_files;
mod byo;
mod connections;
mod dag;
mod inputs;
mod leases;
mod load;
mod logs;
mod maintenance;
mod refusals;
mod restart;
mod roles;
mod shutdown;
mod simulate;
mod storage;
mod uncertainty;
mod undefined;
mod views;
