//! The deployment files (docker/) agree with the code: every config they mount loads and passes
//! the same checks `torqued serve` and `torqued edge run` apply, and the paths and commands the
//! Dockerfile and compose file name exist. (The images themselves are not built here: no Docker
//! engine; CI lints the Dockerfile with hadolint and validates compose with docker-compose.)

use std::path::{Path, PathBuf};

use torqued::edge::config::{EdgeConfig, ServerStream, Transport};
use torqued::server::config::{ConfigFile, Overrides, Settings};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(root().join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

#[test]
fn the_server_configs_resolve_as_torqued_serve_resolves_them() {
    for (name, loopback) in [("torqued.toml", true), ("torqued-sim.toml", false)] {
        let path = root().join("docker/config").join(name);
        let file = ConfigFile::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        let s = Settings::resolve(Some(&file), &Overrides::default())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let torqued::server::listener::ListenAddr::Tcp(listen) = s.listen else {
            panic!("{name}: compose serves TCP");
        };
        assert_eq!(listen.ip().is_loopback(), loopback, "{name}");
        assert_eq!(
            listen.port(),
            50051,
            "{name}: the port compose and the health check use"
        );
        assert_eq!(
            s.also_listen,
            vec!["unix:/run/torqued/torqued.sock".parse().unwrap()],
            "{name}: the socket the agent's config names, in the shared volume"
        );
    }
}

#[test]
fn the_edge_configs_pass_the_agents_checks() {
    let arm = EdgeConfig::load(&root().join("docker/config/edge.toml")).unwrap();
    assert_eq!(
        arm.transport,
        Transport::Socketcan {
            interface: "can0".into()
        }
    );
    assert_eq!(arm.server_url, "unix:/run/torqued/torqued.sock");
    assert_eq!(
        arm.server_stream,
        ServerStream::Framed,
        "the co-located stream"
    );
    assert_eq!(
        arm.control_listen, "127.0.0.1:9310",
        "the compose health check's address"
    );
    assert!(arm.realtime.priority > 0 && arm.realtime.lock_memory);
    assert!(
        !arm.lockstep && !arm.arm_on_start,
        "a real arm is armed by an operator"
    );
    let sim = EdgeConfig::load(&root().join("docker/config/edge-sim.toml")).unwrap();
    assert_eq!(sim.transport, Transport::Sim);
    assert_eq!(sim.server_url, "unix:/run/torqued/torqued.sock");
    assert_eq!(sim.server_stream, ServerStream::Framed);
    assert!(
        !sim.arm_on_start,
        "restarts never arm, in the sim profile too"
    );
}

#[test]
fn the_dockerfile_and_compose_name_files_and_commands_that_exist() {
    let dockerfile = read("docker/Dockerfile");
    assert!(dockerfile.contains("COPY docker/config/ /etc/torqued/"));
    assert!(dockerfile.contains("\"health\", \"--url\", \"http://127.0.0.1:50051\""));
    assert!(dockerfile.contains("USER 65532:65532"), "non-root");
    let ignore = read(".dockerignore");
    assert!(
        ignore.lines().any(|l| l == "target/"),
        "the build context leaves target/ out"
    );
    let compose = read("docker/compose.yaml");
    for mount in [
        "./config/torqued.toml:/etc/torqued/torqued.toml:ro",
        "./config/edge.toml:/etc/torqued/edge.toml:ro",
        "./config/torqued-sim.toml:/etc/torqued/torqued-sim.toml:ro",
        "./config/edge-sim.toml:/etc/torqued/edge-sim.toml:ro",
    ] {
        assert!(compose.contains(mount), "{mount}");
        let host = mount.trim_start_matches("./").split(':').next().unwrap();
        assert!(
            Path::new(&root().join("docker").join(host)).exists(),
            "{host}"
        );
    }
    // Server and agent share the socket's directory in a volume, in both profiles; the image
    // makes it the non-root user's.
    for mount in ["torqued-run:/run/torqued", "torqued-sim-run:/run/torqued"] {
        assert_eq!(
            compose.matches(mount).count(),
            2,
            "{mount} in server and agent"
        );
    }
    assert!(dockerfile.contains("--chown=65532:65532 /out/run /run/torqued"));
    for needed in ["SYS_NICE", "IPC_LOCK", "rtprio: 99", "network_mode: host"] {
        assert!(compose.contains(needed), "{needed}");
    }
    assert!(
        !compose.contains("arm_on_start"),
        "nothing in compose may arm"
    );
    // The commands compose runs are commands the binary has.
    for args in [
        &["serve", "--help"][..],
        &["edge", "run", "--help"][..],
        &["edge", "status", "--help"][..],
        &["health", "--help"][..],
    ] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_torqued"))
            .args(args)
            .output()
            .unwrap();
        assert!(out.status.success(), "torqued {args:?}");
    }
}
