//! The server's settings: a TOML file (`examples/torqued.toml` documents every key), overridden
//! by environment variables and flags (flag > environment > file > default). Errors name where
//! the bad value came from: the flag and its variable, or the file, its line and the key.
//!
//! ```
//! use torqued::server::config::{ConfigFile, Overrides, Settings};
//! let file = ConfigFile::parse("[server]\nmax_sessions = 8\n", "torqued.toml".as_ref()).unwrap();
//! let over = Overrides { max_sessions: Some(4), ..Default::default() };
//! let s = Settings::resolve(Some(&file), &over).unwrap();
//! assert_eq!(s.limits.max_sessions, 4); // the flag wins over the file
//! assert_eq!(s.listen.to_string(), "127.0.0.1:50051");
//! ```

use std::net::SocketAddr;

use crate::server::listener::ListenAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;
use toml::Spanned;

use super::auth::Tokens;
use super::Limits;
use crate::config_file::{self, Source};

/// The address served when nothing else is said: loopback, so the quickstart needs no TLS.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:50051";

/// Log lines as text or as one JSON object each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    #[default]
    Text,
    Json,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct FileServer {
    listen: Option<ListenList>,
    metrics_listen: Option<SocketAddr>,
    insecure: Option<bool>,
    max_sessions: Option<Spanned<i64>>,
    max_sessions_per_principal: Option<Spanned<i64>>,
    detach_grace_s: Option<Spanned<f64>>,
    attach_timeout_s: Option<Spanned<f64>>,
    /// Concurrent HTTP/2 streams per connection, 1..=1000.
    max_streams_per_connection: Option<Spanned<i64>>,
    /// Threads serving connections, 1..=256 (default: one per core).
    connection_threads: Option<Spanned<i64>>,
    shutdown_grace_s: Option<Spanned<f64>>,
}

/// `listen = "ADDR"` or `listen = ["ADDR", "unix:PATH", …]`: one address or several.
#[derive(Debug, Clone)]
struct ListenList(Vec<ListenAddr>);

impl<'de> Deserialize<'de> for ListenList {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visit;
        impl<'de> serde::de::Visitor<'de> for Visit {
            type Value = ListenList;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an address (HOST:PORT or unix:PATH) or a list of them")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<ListenList, E> {
                v.parse().map(|a| ListenList(vec![a])).map_err(E::custom)
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> Result<ListenList, A::Error> {
                let mut all = Vec::new();
                while let Some(a) = seq.next_element::<ListenAddr>()? {
                    all.push(a);
                }
                if all.is_empty() {
                    return Err(serde::de::Error::custom(
                        "an empty list: give at least one address",
                    ));
                }
                Ok(ListenList(all))
            }
        }
        d.deserialize_any(Visit)
    }
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct FileLog {
    format: Option<LogFormat>,
    filter: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileTls {
    cert: PathBuf,
    key: PathBuf,
    client_ca: Option<PathBuf>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileToken {
    principal: String,
    token: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileArm {
    name: String,
    agent: String,
    #[serde(default)]
    users: Vec<String>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct FileExperiments {
    data_dir: Option<PathBuf>,
    database_url: Option<Spanned<String>>,
    lease_s: Option<Spanned<f64>>,
    arm_run_margin_s: Option<Spanned<f64>>,
    workers: Option<Spanned<i64>>,
    admins: Vec<String>,
    max_queued_per_principal: Option<Spanned<i64>>,
    max_watches_per_principal: Option<Spanned<i64>>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct FileConfig {
    server: FileServer,
    log: FileLog,
    experiments: FileExperiments,
    tls: Option<Spanned<FileTls>>,
    tokens: Vec<Spanned<FileToken>>,
    arms: Vec<Spanned<FileArm>>,
}

/// A parsed config file, with the lines of its values kept for messages.
#[derive(Debug)]
pub struct ConfigFile {
    path: PathBuf,
    text: String,
    file: FileConfig,
}

/// A setting that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}:{line}: {message}")]
    Syntax {
        path: String,
        line: usize,
        message: String,
    },
    /// `origin` is `file:line: key` or the flag and its environment variable.
    #[error("{origin}: {reason}")]
    Invalid { origin: String, reason: String },
}

impl ConfigFile {
    /// Reads and parses a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = config_file::read(path).map_err(|e| ConfigError::Read {
            path: e.path,
            source: e.source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses config text; `path` is used in messages and to resolve relative TLS paths.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let shown = path.display().to_string();
        let file: FileConfig =
            Source::new(&shown, text)
                .parse()
                .map_err(|e| ConfigError::Syntax {
                    path: e.path,
                    line: e.line,
                    message: e.message,
                })?;
        Ok(Self {
            path: path.to_path_buf(),
            text: text.to_string(),
            file,
        })
    }

    /// `file:line: key` of a value in the file.
    fn at<T>(&self, v: &Spanned<T>, key: &str) -> String {
        format!(
            "{}:{}: {key}",
            self.path.display(),
            config_file::line(&self.text, v.span())
        )
    }

    /// A path in the file, relative to the file's directory.
    fn relative(&self, p: &Path) -> PathBuf {
        match self.path.parent() {
            Some(dir) if p.is_relative() => dir.join(p),
            _ => p.to_path_buf(),
        }
    }
}

/// Values given by flags or the environment (clap merges the two, the flag winning).
#[derive(Debug, Default, Clone)]
pub struct Overrides {
    pub listen: Option<ListenAddr>,
    /// More addresses (`--listen` given again), served with `listen`; only with `listen`.
    pub also_listen: Vec<ListenAddr>,
    pub metrics_listen: Option<SocketAddr>,
    /// `--insecure` can only turn insecure mode on.
    pub insecure: bool,
    pub max_sessions: Option<usize>,
    pub max_sessions_per_principal: Option<usize>,
    pub detach_grace_s: Option<f64>,
    pub shutdown_grace_s: Option<f64>,
    pub log_format: Option<LogFormat>,
    pub log_filter: Option<String>,
    pub data_dir: Option<PathBuf>,
    pub database_url: Option<String>,
    pub experiment_workers: Option<usize>,
}

/// PEM files of the server's TLS identity and, for mTLS, the CA that client certificates must
/// chain to.
#[derive(Debug, Clone, PartialEq)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
    pub client_ca: Option<PathBuf>,
}

impl TlsFiles {
    /// Reads the files into tonic's TLS configuration.
    pub fn load(&self) -> Result<tonic::transport::ServerTlsConfig, ConfigError> {
        let read = |p: &Path| {
            std::fs::read(p).map_err(|source| ConfigError::Read {
                path: p.display().to_string(),
                source,
            })
        };
        let identity = tonic::transport::Identity::from_pem(read(&self.cert)?, read(&self.key)?);
        let mut tls = tonic::transport::ServerTlsConfig::new().identity(identity);
        if let Some(ca) = &self.client_ca {
            tls = tls.client_ca_root(tonic::transport::Certificate::from_pem(read(ca)?));
        }
        Ok(tls)
    }
}

/// Everything `torqued serve` needs, resolved and checked.
#[derive(Debug, Clone)]
pub struct Settings {
    /// `HOST:PORT`, or `unix:PATH` (a Unix domain socket, mode 0660).
    pub listen: ListenAddr,
    /// Further addresses served alike (`--listen` repeated, or a `listen` list): e.g. TCP for
    /// remote clients and a Unix socket for the agent beside the server.
    pub also_listen: Vec<ListenAddr>,
    pub metrics_listen: Option<SocketAddr>,
    pub insecure: bool,
    pub limits: Limits,
    /// How long a shutdown waits for streams and calls to finish.
    pub shutdown_grace: Duration,
    /// Threads serving connections, each a current-thread runtime ([`super::connection_threads`]).
    pub connection_threads: usize,
    pub tokens: Option<Tokens>,
    pub tls: Option<TlsFiles>,
    pub log_format: LogFormat,
    /// An `EnvFilter` directive, e.g. `info` or `torqued=debug`.
    pub log_filter: String,
    /// The experiment queue, when a data directory is given.
    pub experiments: Option<super::experiments::ExperimentOptions>,
}

fn invalid(origin: impl Into<String>, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        origin: origin.into(),
        reason: reason.into(),
    }
}

/// Picks flag > file > default for a count, refusing values outside `1..=max`.
fn count(
    flag: Option<usize>,
    flag_name: &str,
    file: Option<(&ConfigFile, &Spanned<i64>)>,
    key: &str,
    default: usize,
    max: usize,
) -> Result<usize, ConfigError> {
    let (v, origin) = match (flag, file) {
        (Some(v), _) => (v as i64, flag_name.to_string()),
        (None, Some((f, s))) => (*s.get_ref(), f.at(s, key)),
        (None, None) => return Ok(default),
    };
    if v < 1 || v as u64 > max as u64 {
        return Err(invalid(origin, format!("must be in 1..={max}, got {v}")));
    }
    Ok(v as usize)
}

/// Picks flag > file > default for a duration in seconds, refusing values outside `(0, max]`.
fn seconds(
    flag: Option<f64>,
    flag_name: &str,
    file: Option<(&ConfigFile, &Spanned<f64>)>,
    key: &str,
    default: f64,
    max: f64,
) -> Result<Duration, ConfigError> {
    let (v, origin) = match (flag, file) {
        (Some(v), _) => (v, flag_name.to_string()),
        (None, Some((f, s))) => (*s.get_ref(), f.at(s, key)),
        (None, None) => (default, String::new()),
    };
    if !(v.is_finite() && v > 0.0 && v <= max) {
        return Err(invalid(origin, format!("must be in (0, {max}] s, got {v}")));
    }
    Ok(Duration::from_secs_f64(v))
}

/// `[[arms]]`: open without tokens and without arms (every caller is `anonymous`); otherwise
/// only the arms listed, each entry checked (its name, its principals known to `[[tokens]]`).
fn arm_access(
    file: Option<&ConfigFile>,
    tokens: Option<&Tokens>,
) -> Result<super::arms::ArmAccess, ConfigError> {
    use super::arms::{ArmAccess, ArmRule};
    let entries = file.map_or(&[][..], |f| &f.file.arms[..]);
    let Some(tokens) = tokens else {
        if let (Some(f), Some(first)) = (file, entries.first()) {
            return Err(invalid(
                f.at(first, "arms"),
                "[[arms]] needs [[tokens]]: without them every caller is 'anonymous', so an \
                 arm's agent and users cannot be told apart",
            ));
        }
        return Ok(ArmAccess::open());
    };
    let mut rules: Vec<ArmRule> = Vec::with_capacity(entries.len());
    if let Some(f) = file {
        for (i, entry) in entries.iter().enumerate() {
            let a = entry.get_ref();
            let at = |key: &str| f.at(entry, &format!("arms[{i}].{key}"));
            crate::wire::arm_name::check_arm_name(&a.name).map_err(|r| invalid(at("name"), r))?;
            if let Some(j) = rules.iter().position(|r| r.name == a.name) {
                return Err(invalid(
                    at("name"),
                    format!("'{}' is already arms[{j}]", a.name),
                ));
            }
            for (key, p) in
                std::iter::once(("agent", &a.agent)).chain(a.users.iter().map(|u| ("users", u)))
            {
                if !tokens.has_principal(p) {
                    return Err(invalid(
                        at(key),
                        format!("no [[tokens]] entry names principal '{p}'"),
                    ));
                }
            }
            rules.push(ArmRule {
                name: a.name.clone(),
                agent: a.agent.clone(),
                users: a.users.clone(),
            });
        }
    }
    Ok(ArmAccess::named(rules))
}

impl Settings {
    /// Flags and environment over the file over the defaults.
    pub fn resolve(file: Option<&ConfigFile>, over: &Overrides) -> Result<Self, ConfigError> {
        let fs = file.map(|f| &f.file.server);
        let defaults = Limits::default();
        let max_sessions = count(
            over.max_sessions,
            "--max-sessions (TORQUED_MAX_SESSIONS)",
            file.zip(fs.and_then(|s| s.max_sessions.as_ref())),
            "server.max_sessions",
            defaults.max_sessions,
            100_000,
        )?;
        let per_principal = count(
            over.max_sessions_per_principal,
            "--max-sessions-per-principal (TORQUED_MAX_SESSIONS_PER_PRINCIPAL)",
            file.zip(fs.and_then(|s| s.max_sessions_per_principal.as_ref())),
            "server.max_sessions_per_principal",
            super::default_sessions_per_principal(max_sessions),
            max_sessions,
        )?;
        let max_streams_per_connection = count(
            None,
            "",
            file.zip(fs.and_then(|s| s.max_streams_per_connection.as_ref())),
            "server.max_streams_per_connection",
            super::DEFAULT_MAX_STREAMS_PER_CONNECTION as usize,
            1000,
        )? as u32;
        let connection_threads = count(
            None,
            "",
            file.zip(fs.and_then(|s| s.connection_threads.as_ref())),
            "server.connection_threads",
            crate::runtime_threads::default_count(),
            256,
        )?;
        let attach_timeout = seconds(
            None,
            "",
            file.zip(fs.and_then(|s| s.attach_timeout_s.as_ref())),
            "server.attach_timeout_s",
            super::DEFAULT_ATTACH_TIMEOUT.as_secs_f64(),
            600.0,
        )?;
        let detach_grace = seconds(
            over.detach_grace_s,
            "--detach-grace-s (TORQUED_DETACH_GRACE_S)",
            file.zip(fs.and_then(|s| s.detach_grace_s.as_ref())),
            "server.detach_grace_s",
            defaults.detach_grace.as_secs_f64(),
            86_400.0,
        )?;
        let shutdown_grace = seconds(
            over.shutdown_grace_s,
            "--shutdown-grace-s (TORQUED_SHUTDOWN_GRACE_S)",
            file.zip(fs.and_then(|s| s.shutdown_grace_s.as_ref())),
            "server.shutdown_grace_s",
            5.0,
            600.0,
        )?;
        let tokens = match file {
            Some(f) if !f.file.tokens.is_empty() => {
                let pairs = f
                    .file
                    .tokens
                    .iter()
                    .map(|t| (t.get_ref().principal.clone(), t.get_ref().token.clone()))
                    .collect();
                Some(Tokens::new(pairs).map_err(|e| {
                    let index = match e {
                        super::auth::TokenError::TooShort { index }
                        | super::auth::TokenError::NotHeaderSafe { index }
                        | super::auth::TokenError::EmptyPrincipal { index }
                        | super::auth::TokenError::Duplicate { index, .. } => index,
                    };
                    invalid(f.at(&f.file.tokens[index], "tokens"), e.to_string())
                })?)
            }
            _ => None,
        };
        let fe = file.map(|f| &f.file.experiments);
        let workers = count(
            over.experiment_workers,
            "--experiment-workers (TORQUED_EXPERIMENT_WORKERS)",
            file.zip(fe.and_then(|e| e.workers.as_ref())),
            "experiments.workers",
            crate::experiment::scheduler::default_workers(),
            256,
        )?;
        let data_dir = over.data_dir.clone().or_else(|| {
            file.and_then(|f| {
                f.file
                    .experiments
                    .data_dir
                    .as_deref()
                    .map(|p| f.relative(p))
            })
        });
        // Where the URL came from, for its own error: the flag, or its line in the file.
        let database_url = match (&over.database_url, file) {
            (Some(url), _) => Some((url.clone(), "--database-url (TORQUED_DATABASE_URL)".into())),
            (None, Some(f)) => f
                .file
                .experiments
                .database_url
                .as_ref()
                .map(|u| (u.get_ref().clone(), f.at(u, "experiments.database_url"))),
            (None, None) => None,
        };
        let lease = seconds(
            None,
            "",
            file.zip(fe.and_then(|e| e.lease_s.as_ref())),
            "experiments.lease_s",
            10.0,
            3600.0,
        )?;
        let arm_run_margin = seconds(
            None,
            "",
            file.zip(fe.and_then(|e| e.arm_run_margin_s.as_ref())),
            "experiments.arm_run_margin_s",
            crate::experiment::arm_worker::DEFAULT_RUN_MARGIN.as_secs_f64(),
            3600.0,
        )?;
        use super::experiments::Storage;
        let storage = match (data_dir, database_url) {
            (Some(_), Some(_)) => {
                return Err(invalid(
                    "--database-url (TORQUED_DATABASE_URL) / experiments.database_url",
                    "give a data directory (SQLite) or a database URL (PostgreSQL), not both",
                ))
            }
            (Some(data_dir), None) => Some(Storage::Sqlite { data_dir }),
            (None, Some((url, origin))) => {
                if !(url.starts_with("postgres://") || url.starts_with("postgresql://")) {
                    return Err(invalid(
                        origin,
                        format!("must start with postgres:// or postgresql://, got '{url}'"),
                    ));
                }
                Some(Storage::Postgres { url, lease })
            }
            (None, None) => None,
        };
        let arms = arm_access(file, tokens.as_ref())?;
        let experiment_defaults = super::experiments::ExperimentLimits::default();
        let experiment_limits = super::experiments::ExperimentLimits {
            max_queued_per_principal: count(
                None,
                "",
                file.zip(fe.and_then(|e| e.max_queued_per_principal.as_ref())),
                "experiments.max_queued_per_principal",
                experiment_defaults.max_queued_per_principal,
                100_000,
            )?,
            max_watches_per_principal: count(
                None,
                "",
                file.zip(fe.and_then(|e| e.max_watches_per_principal.as_ref())),
                "experiments.max_watches_per_principal",
                experiment_defaults.max_watches_per_principal,
                10_000,
            )?,
        };
        let experiments = storage.map(|storage| super::experiments::ExperimentOptions {
            storage,
            workers,
            admins: fe.map(|e| e.admins.clone()).unwrap_or_default(),
            arm_run_margin,
            arms,
            limits: experiment_limits,
        });
        let tls = file.and_then(|f| {
            f.file.tls.as_ref().map(|t| TlsFiles {
                cert: f.relative(&t.get_ref().cert),
                key: f.relative(&t.get_ref().key),
                client_ca: t.get_ref().client_ca.as_deref().map(|p| f.relative(p)),
            })
        });
        // Flags replace the file's whole list.
        let mut listens = match &over.listen {
            Some(first) => std::iter::once(first.clone())
                .chain(over.also_listen.iter().cloned())
                .collect(),
            None => fs
                .and_then(|s| s.listen.clone())
                .map(|l| l.0)
                .unwrap_or_default(),
        };
        let listen = if listens.is_empty() {
            ListenAddr::Tcp(SocketAddr::from(([127, 0, 0, 1], 50051)))
        } else {
            listens.remove(0)
        };
        let settings = Self {
            listen,
            also_listen: listens,
            metrics_listen: over.metrics_listen.or(fs.and_then(|s| s.metrics_listen)),
            insecure: over.insecure || fs.and_then(|s| s.insecure).unwrap_or(false),
            limits: Limits {
                max_sessions,
                max_sessions_per_principal: per_principal,
                detach_grace,
                attach_timeout,
                max_streams_per_connection,
            },
            shutdown_grace,
            connection_threads,
            tokens,
            tls,
            log_format: over
                .log_format
                .or(file.and_then(|f| f.file.log.format))
                .unwrap_or_default(),
            log_filter: over
                .log_filter
                .clone()
                .or(file.and_then(|f| f.file.log.filter.clone()))
                .unwrap_or_else(|| "info".to_string()),
            experiments,
        };
        settings.check_exposure()?;
        Ok(settings)
    }

    /// Refuses to serve a non-loopback address without both TLS and tokens, unless insecure
    /// mode was asked for.
    fn check_exposure(&self) -> Result<(), ConfigError> {
        let exposed = |a: &SocketAddr| !a.ip().is_loopback();
        if self.insecure {
            return Ok(());
        }
        let exposed_listen = std::iter::once(&self.listen)
            .chain(&self.also_listen)
            .find(|l| l.is_exposed());
        if let Some(listen) = exposed_listen.filter(|_| self.tls.is_none() || self.tokens.is_none())
        {
            let missing = match (self.tls.is_none(), self.tokens.is_none()) {
                (true, true) => "TLS ([tls]) and tokens ([[tokens]])",
                (true, false) => "TLS ([tls])",
                _ => "tokens ([[tokens]])",
            };
            return Err(invalid(
                format!("listen {listen}"),
                format!(
                    "not a loopback address, and the config has no {missing}; configure them, \
                     or pass --insecure to serve it anyway"
                ),
            ));
        }
        if let Some(m) = self.metrics_listen.filter(exposed) {
            return Err(invalid(
                format!("metrics_listen {m}"),
                "the metrics endpoint is plain HTTP without authentication: bind it to \
                 loopback, or pass --insecure",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> ConfigFile {
        ConfigFile::parse(text, Path::new("/etc/torqued/torqued.toml")).unwrap()
    }

    #[test]
    fn defaults_without_any_config() {
        let s = Settings::resolve(None, &Overrides::default()).unwrap();
        assert_eq!(s.listen.to_string(), DEFAULT_LISTEN);
        assert_eq!(s.limits, Limits::default());
        assert!(s.tokens.is_none() && s.tls.is_none() && !s.insecure);
        assert_eq!(s.log_filter, "info");
    }

    #[test]
    fn the_example_file_parses_and_resolves() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/torqued.toml");
        let f = ConfigFile::load(&path).unwrap();
        let s = Settings::resolve(Some(&f), &Overrides::default()).unwrap();
        assert_eq!(s.limits.max_sessions, 64);
        assert_eq!(s.limits.max_sessions_per_principal, 16);
        assert!(s.tokens.is_some());
        let arms = &s.experiments.as_ref().unwrap().arms;
        let who = crate::server::auth::Principal::from;
        assert!(arms.may_register("arm1", &who("edge-agent-arm1")).is_ok());
        assert!(arms.may_submit("arm1", &who("lab-a"), false).is_ok());
        assert!(arms.may_register("arm1", &who("lab-a")).is_err());
        let tls = s.tls.unwrap();
        assert!(tls.cert.starts_with(path.parent().unwrap()));
    }

    #[test]
    fn listen_takes_one_address_or_a_list_and_checks_each() {
        let f = parse("[server]\nlisten = [\"127.0.0.1:1\", \"unix:/run/torqued/torqued.sock\"]\n");
        let s = Settings::resolve(Some(&f), &Overrides::default()).unwrap();
        assert_eq!(s.listen.to_string(), "127.0.0.1:1");
        assert_eq!(
            s.also_listen,
            vec!["unix:/run/torqued/torqued.sock".parse().unwrap()]
        );
        // Flags replace the file's list.
        let over = Overrides {
            listen: Some("127.0.0.1:2".parse().unwrap()),
            ..Default::default()
        };
        let s = Settings::resolve(Some(&f), &over).unwrap();
        assert_eq!(s.listen.to_string(), "127.0.0.1:2");
        assert!(s.also_listen.is_empty());
        // The second address is held to the same exposure rule as the first.
        let f = parse("[server]\nlisten = [\"127.0.0.1:1\", \"0.0.0.0:2\"]\n");
        let e = Settings::resolve(Some(&f), &Overrides::default()).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("listen 0.0.0.0:2: not a loopback"),
            "{e}"
        );
        let e = ConfigFile::parse("[server]\nlisten = []\n", Path::new("c.toml")).unwrap_err();
        assert!(e.to_string().contains("at least one address"), "{e}");
        let e = ConfigFile::parse("[server]\nlisten = [\"nowhere\"]\n", Path::new("c.toml"))
            .unwrap_err();
        assert!(e.to_string().contains("unix:PATH"), "{e}");
    }

    #[test]
    fn a_flag_beats_the_file_which_beats_the_default() {
        let f = parse("[server]\nmax_sessions = 8\ndetach_grace_s = 2.5\n");
        let s = Settings::resolve(Some(&f), &Overrides::default()).unwrap();
        assert_eq!(s.limits.max_sessions, 8);
        // A quarter of the server's, so one client cannot take them all.
        assert_eq!(s.limits.max_sessions_per_principal, 2);
        assert_eq!(
            s.limits.attach_timeout,
            super::super::DEFAULT_ATTACH_TIMEOUT
        );
        assert_eq!(s.limits.detach_grace, Duration::from_millis(2500));
        let over = Overrides {
            detach_grace_s: Some(1.0),
            ..Default::default()
        };
        let s = Settings::resolve(Some(&f), &over).unwrap();
        assert_eq!(s.limits.detach_grace, Duration::from_secs(1));
    }

    #[test]
    fn connection_threads_default_to_one_per_core_and_are_checked() {
        let s = Settings::resolve(None, &Overrides::default()).unwrap();
        assert_eq!(
            s.connection_threads,
            std::thread::available_parallelism().unwrap().get()
        );
        let f = parse("[server]\nconnection_threads = 3\n");
        let s = Settings::resolve(Some(&f), &Overrides::default()).unwrap();
        assert_eq!(s.connection_threads, 3);
        let f = parse("[server]\nmax_sessions = 8\nconnection_threads = 0\n");
        let e = Settings::resolve(Some(&f), &Overrides::default()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "/etc/torqued/torqued.toml:3: server.connection_threads: must be in 1..=256, got 0"
        );
    }

    #[test]
    fn errors_name_the_file_line_and_key_or_the_flag() {
        let text = "[server]\nlisten = \"127.0.0.1:1\"\nmax_sessions = 0\n";
        let e = Settings::resolve(Some(&parse(text)), &Overrides::default()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "/etc/torqued/torqued.toml:3: server.max_sessions: must be in 1..=100000, got 0"
        );
        let over = Overrides {
            detach_grace_s: Some(f64::NAN),
            ..Default::default()
        };
        let e = Settings::resolve(None, &over).unwrap_err().to_string();
        assert!(
            e.starts_with("--detach-grace-s (TORQUED_DETACH_GRACE_S): "),
            "{e}"
        );
        let e = ConfigFile::parse("[server]\nlisten = \"nowhere\"\n", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("c.toml:2: "), "{e}");
        let e = ConfigFile::parse("[server]\nlisen = 1\n", Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("c.toml:2: ") && e.contains("lisen"), "{e}");
        let text = "[[tokens]]\nprincipal = \"a\"\ntoken = \"0123456789abcdef\"\n\n\
                    [[tokens]]\nprincipal = \"b\"\ntoken = \"short\"\n";
        let e = Settings::resolve(Some(&parse(text)), &Overrides::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("/etc/torqued/torqued.toml:5: tokens: tokens[1].token: shorter"),
            "{e}"
        );
    }

    #[test]
    fn exposure_needs_tls_and_tokens_or_insecure() {
        let public = Overrides {
            listen: Some("0.0.0.0:50051".parse().unwrap()),
            ..Default::default()
        };
        let e = Settings::resolve(None, &public).unwrap_err().to_string();
        assert!(e.contains("TLS ([tls]) and tokens"), "{e}");
        let tokens_only = parse("[[tokens]]\nprincipal = \"a\"\ntoken = \"0123456789abcdef\"\n");
        let e = Settings::resolve(Some(&tokens_only), &public)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no TLS ([tls])"), "{e}");
        let both = parse(
            "[tls]\ncert = \"s.pem\"\nkey = \"s.key\"\n\
             [[tokens]]\nprincipal = \"a\"\ntoken = \"0123456789abcdef\"\n",
        );
        assert!(Settings::resolve(Some(&both), &public).is_ok());
        let insecure = Overrides {
            insecure: true,
            ..public
        };
        assert!(Settings::resolve(None, &insecure).unwrap().insecure);
        let metrics = Overrides {
            metrics_listen: Some("0.0.0.0:9464".parse().unwrap()),
            ..Default::default()
        };
        assert!(Settings::resolve(None, &metrics).is_err());
    }

    #[test]
    fn a_key_sharing_a_prefix_is_reported_at_its_own_line() {
        let text = "[server]\nmax_sessions = 8\nmax_sessions_per_principal = 0\n";
        let e = Settings::resolve(Some(&parse(text)), &Overrides::default()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "/etc/torqued/torqued.toml:3: server.max_sessions_per_principal: must be in \
             1..=8, got 0"
        );
    }

    #[test]
    fn a_database_url_names_the_file_line_or_the_flag_it_came_from() {
        let f = parse("[experiments]\nworkers = 2\ndatabase_url = \"mysql://db/x\"\n");
        let e = Settings::resolve(Some(&f), &Overrides::default())
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "/etc/torqued/torqued.toml:3: experiments.database_url: must start with \
             postgres:// or postgresql://, got 'mysql://db/x'"
        );
        let over = Overrides {
            database_url: Some("mysql://db/y".into()),
            ..Default::default()
        };
        let e = Settings::resolve(Some(&f), &over).unwrap_err().to_string();
        assert!(
            e.starts_with("--database-url (TORQUED_DATABASE_URL): must start with"),
            "{e}"
        );
    }

    #[test]
    fn the_arm_run_margin_has_a_default_and_a_range() {
        let over = Overrides::default();
        let f = parse("[experiments]\ndata_dir = \"d\"\n");
        let x = Settings::resolve(Some(&f), &over).unwrap().experiments;
        assert_eq!(x.unwrap().arm_run_margin, Duration::from_secs(5));
        let f = parse("[experiments]\ndata_dir = \"d\"\narm_run_margin_s = 30.0\n");
        let x = Settings::resolve(Some(&f), &over).unwrap().experiments;
        assert_eq!(x.unwrap().arm_run_margin, Duration::from_secs(30));
        let f = parse("[experiments]\ndata_dir = \"d\"\narm_run_margin_s = 0.0\n");
        let e = Settings::resolve(Some(&f), &over).unwrap_err().to_string();
        assert_eq!(
            e,
            "/etc/torqued/torqued.toml:3: experiments.arm_run_margin_s: must be in (0, 3600] s, got 0"
        );
    }

    #[test]
    fn arms_are_open_without_tokens_and_named_with_them() {
        let resolve = |text: &str| {
            Settings::resolve(Some(&parse(text)), &Overrides::default())
                .map(|s| s.experiments.map(|e| e.arms))
        };
        let who = crate::server::auth::Principal::from;
        let dev = resolve("[experiments]\ndata_dir = \"d\"\n")
            .unwrap()
            .unwrap();
        assert!(dev.is_open());
        let tokens = "[experiments]\ndata_dir = \"d\"\n[[tokens]]\nprincipal = \"a\"\ntoken = \"0123456789abcdef\"\n[[tokens]]\nprincipal = \"agent\"\ntoken = \"0123456789abcdeg\"\n";
        // Tokens without [[arms]]: no arm at all.
        let closed = resolve(tokens).unwrap().unwrap();
        assert!(!closed.is_open());
        assert!(closed.may_register("x", &who("agent")).is_err());
        let named = resolve(&format!(
            "{tokens}[[arms]]\nname = \"x\"\nagent = \"agent\"\nusers = [\"a\"]\n"
        ))
        .unwrap()
        .unwrap();
        assert!(named.may_register("x", &who("agent")).is_ok());
        assert!(named.may_submit("x", &who("a"), false).is_ok());
        for (arms, want) in [
            (
                "[[arms]]\nname = \"x\"\nagent = \"nobody\"\n",
                "/etc/torqued/torqued.toml:9: arms[0].agent: no [[tokens]] entry names principal 'nobody'",
            ),
            (
                "[[arms]]\nname = \"x\"\nagent = \"agent\"\nusers = [\"zed\"]\n",
                "/etc/torqued/torqued.toml:9: arms[0].users: no [[tokens]] entry names principal 'zed'",
            ),
            (
                "[[arms]]\nname = \"sim\"\nagent = \"agent\"\n",
                "/etc/torqued/torqued.toml:9: arms[0].name: \"sim\" is the simulated arm, not an arm's name",
            ),
            (
                "[[arms]]\nname = \"x\"\nagent = \"agent\"\n[[arms]]\nname = \"x\"\nagent = \"agent\"\n",
                "/etc/torqued/torqued.toml:12: arms[1].name: 'x' is already arms[0]",
            ),
        ] {
            let e = resolve(&format!("{tokens}{arms}")).unwrap_err();
            assert_eq!(e.to_string(), want);
        }
        let e = resolve("[[arms]]\nname = \"x\"\nagent = \"agent\"\n").unwrap_err();
        assert!(
            e.to_string()
                .starts_with("/etc/torqued/torqued.toml:1: arms: [[arms]] needs [[tokens]]"),
            "{e}"
        );
    }
}
