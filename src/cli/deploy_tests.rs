//! Keeps docker-compose.yml (one SQLite coordinator), docker-compose.postgres.yml (two
//! replicas on PostgreSQL) and the Dockerfile in step with the CLI: docker does not run in CI,
//! so every opesel service's command line is parsed by the binary's own clap parser with the
//! service's environment, and the image's entry point and user are checked.

use std::collections::BTreeMap;
use std::sync::Mutex;

use clap::Parser;

use super::{Cli, Command};

const COMPOSE: &str = include_str!("../../docker-compose.yml");
const COMPOSE_POSTGRES: &str = include_str!("../../docker-compose.postgres.yml");
const DOCKERFILE: &str = include_str!("../../Dockerfile");

/// The variables clap may read; the tests that set them hold [`ENV`].
const OPESEL_VARS: [&str; 4] = [
    "OPESEL_TOKEN",
    "OPESEL_TOKENS",
    "OPESEL_COORDINATOR",
    "OPESEL_DB",
];

/// The process environment is shared by the tests of this binary running at once.
static ENV: Mutex<()> = Mutex::new(());

/// `${VAR:?message}` and `${VAR}` replaced by a stand-in value naming the variable
/// (`secret-of-VAR`), as compose would with the variable set.
fn interpolate(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find("${") {
        out.push_str(&rest[..i]);
        match rest[i..].find('}') {
            Some(j) => {
                let inner = &rest[i + 2..i + j];
                let name = inner.split([':', '-', '?']).next().unwrap_or(inner);
                out.push_str(&format!("secret-of-{name}"));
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
    image: Option<String>,
    /// Empty for a service that runs its image's own command (the database).
    command: Vec<String>,
    environment: BTreeMap<String, String>,
    volumes: Vec<String>,
    ports: Vec<String>,
    /// The services it waits for, with the condition when one is given.
    depends_on: BTreeMap<String, Option<String>>,
    healthcheck: bool,
}

fn strings(v: Option<&serde_yaml::Value>) -> Vec<String> {
    v.and_then(|v| v.as_sequence())
        .map(|v| {
            v.iter()
                .filter_map(|x| x.as_str().map(str::to_owned))
                .collect()
        })
        .unwrap_or_default()
}

fn services(compose: &str) -> Vec<Service> {
    let mut doc: serde_yaml::Value = serde_yaml::from_str(compose).expect("compose file is YAML");
    doc.apply_merge().expect("YAML merge keys resolve");
    let services = doc
        .get("services")
        .and_then(|s| s.as_mapping())
        .expect("a services mapping");
    services
        .iter()
        .map(|(name, svc)| {
            let name = name.as_str().expect("service names are strings").to_owned();
            let image = svc.get("image").and_then(|i| i.as_str()).map(str::to_owned);
            let command = match svc.get("command") {
                None => Vec::new(),
                Some(c) => c
                    .as_sequence()
                    .unwrap_or_else(|| panic!("{name}: command must be an exec-form list"))
                    .iter()
                    .map(|a| a.as_str().expect("string arguments").to_owned())
                    .collect(),
            };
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
            let depends_on = match svc.get("depends_on") {
                None => BTreeMap::new(),
                Some(serde_yaml::Value::Mapping(m)) => m
                    .iter()
                    .map(|(k, v)| {
                        let k = k.as_str().expect("service names").to_owned();
                        let cond = v
                            .get("condition")
                            .and_then(|c| c.as_str())
                            .map(str::to_owned);
                        (k, cond)
                    })
                    .collect(),
                Some(v) => strings(Some(v)).into_iter().map(|k| (k, None)).collect(),
            };
            Service {
                image,
                command,
                environment,
                volumes: strings(svc.get("volumes")),
                ports: strings(svc.get("ports")),
                depends_on,
                healthcheck: svc.get("healthcheck").is_some(),
                name,
            }
        })
        .collect()
}

/// Parses the service's command line with the CLI, the service's environment (and no other
/// OPESEL_* variable) set while parsing. The caller holds [`ENV`].
fn parse(svc: &Service) -> Cli {
    for key in OPESEL_VARS {
        std::env::remove_var(key);
    }
    for (k, v) in &svc.environment {
        std::env::set_var(k, v);
    }
    let argv = std::iter::once("opesel".to_owned()).chain(svc.command.iter().cloned());
    let cli = Cli::try_parse_from(argv)
        .unwrap_or_else(|e| panic!("{}: {:?} does not parse: {e}", svc.name, svc.command));
    for key in OPESEL_VARS {
        std::env::remove_var(key);
    }
    cli
}

/// A worker's checks, common to both files: its coordinator, its token from the environment,
/// its cache in a volume of its own.
fn check_worker(svc: &Service, cli: &Cli, coordinators: &[&str]) {
    let Command::Worker(args) = &cli.command else {
        panic!("{}: not a worker", svc.name);
    };
    let host = args
        .coordinator
        .strip_prefix("http://")
        .and_then(|h| h.strip_suffix(":8080"))
        .unwrap_or_else(|| panic!("{}: coordinator {}", svc.name, args.coordinator));
    assert!(coordinators.contains(&host), "{}: {host}", svc.name);
    assert!(
        svc.depends_on.contains_key(host),
        "{}: waits for {host}",
        svc.name
    );
    assert_eq!(
        args.token, "secret-of-OPESEL_TOKEN",
        "token from the environment"
    );
    assert!(!svc.command.iter().any(|a| a == "--token"));
    let cache = args.cache_dir.to_str().unwrap_or("");
    assert!(svc
        .volumes
        .iter()
        .any(|v| v.ends_with(&format!(":{cache}"))));
}

#[test]
fn every_compose_command_parses_with_the_cli() {
    let _env = ENV.lock().unwrap_or_else(|e| e.into_inner());
    let services = services(COMPOSE);
    let names: Vec<&str> = services.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["coordinator", "worker-1", "worker-2"]);
    // clap reads `env = ...` arguments from the process environment: give it the service's.
    for svc in &services {
        let cli = parse(svc);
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
            (Command::Worker(_), name) if name.starts_with("worker") => {
                check_worker(svc, &cli, &["coordinator"]);
            }
            (_, name) => panic!("{name}: unexpected subcommand"),
        }
    }
}

#[test]
fn every_postgres_compose_command_parses_with_the_cli() {
    let _env = ENV.lock().unwrap_or_else(|e| e.into_inner());
    let services = services(COMPOSE_POSTGRES);
    let names: Vec<&str> = services.iter().map(|s| s.name.as_str()).collect();
    let replicas = ["coordinator-a", "coordinator-b"];
    assert_eq!(
        names,
        [
            "postgres",
            replicas[0],
            replicas[1],
            "worker-a1",
            "worker-a2",
            "worker-b1",
            "worker-b2"
        ]
    );

    // The database: the postgres image, its data in a volume, a health check the replicas
    // wait for, its user, database and password those of the replicas' URL.
    let pg = &services[0];
    let image = pg.image.as_deref().unwrap_or("");
    assert!(image.starts_with("postgres:"), "{image}");
    assert!(pg.command.is_empty(), "the image's own command");
    assert!(pg.healthcheck, "a health check");
    assert!(pg
        .volumes
        .iter()
        .any(|v| v.ends_with(":/var/lib/postgresql/data")));
    let pg_env = |k: &str| pg.environment.get(k).cloned().unwrap_or_default();
    let want_url = format!(
        "postgres://{}:{}@postgres:5432/{}",
        pg_env("POSTGRES_USER"),
        pg_env("POSTGRES_PASSWORD"),
        pg_env("POSTGRES_DB")
    );
    assert_eq!(pg_env("POSTGRES_PASSWORD"), "secret-of-OPESEL_DB_PASSWORD");

    let mut host_ports = Vec::new();
    let mut workers_of: BTreeMap<String, usize> = BTreeMap::new();
    for svc in &services[1..] {
        assert_eq!(svc.image.as_deref(), Some("opesel:latest"), "{}", svc.name);
        let cli = parse(svc);
        match &cli.command {
            Command::Server(args) => {
                assert!(replicas.contains(&svc.name.as_str()), "{}", svc.name);
                // The URL, password included, comes from the environment.
                assert_eq!(args.db, want_url, "{}", svc.name);
                let db = opesel_server::dburl::DbUrl::parse(&args.db)
                    .unwrap_or_else(|e| panic!("{}: {e}", svc.name));
                assert!(db.is_postgres());
                assert!(!svc.command.iter().any(|a| a == "--db" || a == "--token"));
                assert!(args.tokens.is_empty() && svc.environment.contains_key("OPESEL_TOKENS"));
                assert_eq!(args.listen, "0.0.0.0:8080", "{}", svc.name);
                assert_eq!(
                    svc.depends_on.get("postgres"),
                    Some(&Some("service_healthy".to_owned())),
                    "{}: starts once the database answers",
                    svc.name
                );
                assert_eq!(svc.ports.len(), 1, "{}", svc.name);
                let port = &svc.ports[0];
                assert!(port.starts_with("127.0.0.1:") && port.ends_with(":8080"));
                host_ports.push(port.clone());
            }
            Command::Worker(args) => {
                check_worker(svc, &cli, &replicas);
                let host = args.coordinator.trim_start_matches("http://");
                let host = host.trim_end_matches(":8080").to_owned();
                *workers_of.entry(host).or_default() += 1;
            }
            _ => panic!("{}: unexpected subcommand", svc.name),
        }
    }
    host_ports.sort();
    host_ports.dedup();
    assert_eq!(host_ports.len(), 2, "one host port per replica");
    let want: BTreeMap<String, usize> = replicas.iter().map(|r| (r.to_string(), 2)).collect();
    assert_eq!(workers_of, want, "two workers on each replica");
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
    for svc in services(COMPOSE)
        .into_iter()
        .chain(services(COMPOSE_POSTGRES))
    {
        assert_ne!(svc.command.first().map(String::as_str), Some("opesel"));
    }
}
