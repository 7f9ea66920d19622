//! Keeps docker-compose.yml and the Dockerfile in step with the CLI: docker does not run in
//! CI, so every service's command line is parsed by the binary's own clap parser with the
//! service's environment, and the image's entry point and user are checked.

use std::collections::BTreeMap;

use clap::Parser;

use super::{Cli, Command};

const COMPOSE: &str = include_str!("../../docker-compose.yml");
const DOCKERFILE: &str = include_str!("../../Dockerfile");

/// `${VAR:?message}` and `${VAR}` replaced by a stand-in value, as compose would with the
/// variable set.
fn interpolate(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find("${") {
        out.push_str(&rest[..i]);
        match rest[i..].find('}') {
            Some(j) => {
                out.push_str("secret-from-env");
                rest = &rest[i + j + 1..];
            }
            None => {
                out.push_str(&rest[i..]);
                rest = "";
            }
        }
    }
    out.push_str(rest);
    out
}

struct Service {
    name: String,
    command: Vec<String>,
    environment: BTreeMap<String, String>,
    volumes: Vec<String>,
}

fn services() -> Vec<Service> {
    let doc: serde_yaml::Value = serde_yaml::from_str(COMPOSE).expect("docker-compose.yml is YAML");
    let mut doc = doc;
    doc.apply_merge().expect("YAML merge keys resolve");
    let services = doc
        .get("services")
        .and_then(|s| s.as_mapping())
        .expect("a services mapping");
    services
        .iter()
        .map(|(name, svc)| {
            let name = name.as_str().expect("service names are strings").to_owned();
            let command = svc
                .get("command")
                .and_then(|c| c.as_sequence())
                .unwrap_or_else(|| panic!("{name}: command must be an exec-form list"))
                .iter()
                .map(|a| a.as_str().expect("string arguments").to_owned())
                .collect();
            let environment = svc
                .get("environment")
                .and_then(|e| e.as_mapping())
                .map(|m| {
                    m.iter()
                        .map(|(k, v)| {
                            let k = k.as_str().expect("env names").to_owned();
                            let v = interpolate(v.as_str().expect("env values are strings"));
                            (k, v)
                        })
                        .collect()
                })
                .unwrap_or_default();
            let volumes = svc
                .get("volumes")
                .and_then(|v| v.as_sequence())
                .map(|v| {
                    v.iter()
                        .filter_map(|x| x.as_str().map(str::to_owned))
                        .collect()
                })
                .unwrap_or_default();
            Service {
                name,
                command,
                environment,
                volumes,
            }
        })
        .collect()
}

#[test]
fn every_compose_command_parses_with_the_cli() {
    let services = services();
    let names: Vec<&str> = services.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["coordinator", "worker-1", "worker-2"]);
    // clap reads `env = ...` arguments from the process environment: give it the service's
    // (this is the only test of the binary that touches OPESEL_* variables).
    for svc in &services {
        for key in ["OPESEL_TOKEN", "OPESEL_TOKENS", "OPESEL_COORDINATOR"] {
            std::env::remove_var(key);
        }
        for (k, v) in &svc.environment {
            std::env::set_var(k, v);
        }
        let argv = std::iter::once("opesel".to_owned()).chain(svc.command.iter().cloned());
        let cli = Cli::try_parse_from(argv)
            .unwrap_or_else(|e| panic!("{}: {:?} does not parse: {e}", svc.name, svc.command));
        match (&cli.command, svc.name.as_str()) {
            (Command::Server(args), "coordinator") => {
                let db = args.db.as_str();
                assert!(db.starts_with("/data/"), "the DB lives in the volume: {db}");
                assert!(svc.volumes.iter().any(|v| v.ends_with(":/data")));
                assert!(
                    args.listen.starts_with("0.0.0.0:"),
                    "reachable from the workers"
                );
                assert!(
                    args.tokens.is_empty() && svc.environment.contains_key("OPESEL_TOKENS"),
                    "the token comes from the environment, not the command line"
                );
            }
            (Command::Worker(args), name) if name.starts_with("worker") => {
                assert_eq!(args.coordinator, "http://coordinator:8080");
                assert_eq!(args.token, "secret-from-env", "token from the environment");
                assert!(!svc.command.iter().any(|a| a == "--token"));
                let cache = args.cache_dir.to_str().unwrap_or("");
                assert!(svc
                    .volumes
                    .iter()
                    .any(|v| v.ends_with(&format!(":{cache}"))));
            }
            (_, name) => panic!("{name}: unexpected subcommand"),
        }
    }
    for key in ["OPESEL_TOKEN", "OPESEL_TOKENS"] {
        std::env::remove_var(key);
    }
}

#[test]
fn dockerfile_is_multi_stage_non_root_with_the_binary_as_entry_point() {
    let lines: Vec<&str> = DOCKERFILE
        .lines()
        .map(str::trim)
        .filter(|l| !l.starts_with('#'))
        .collect();
    let froms = lines.iter().filter(|l| l.starts_with("FROM ")).count();
    assert!(froms >= 2, "multi-stage build");
    let user = lines
        .iter()
        .rev()
        .find_map(|l| l.strip_prefix("USER "))
        .expect("a USER line");
    assert!(user != "root" && user != "0", "runs as {user}");
    assert!(lines.contains(&r#"ENTRYPOINT ["opesel"]"#));
    // The compose commands are arguments to that entry point: no "opesel" in front.
    for svc in services() {
        assert_ne!(svc.command.first().map(String::as_str), Some("opesel"));
    }
}
