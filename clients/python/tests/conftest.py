"""Starts a real `torqued serve` process on an ephemeral loopback port for the tests.

The binary is $TORQUED_BIN, or target/release/torqued of this repository (built with cargo if
missing). Rust examples run with the cargo profile $TORQUED_CARGO_PROFILE (default release; CI
says dev, the profile its one build used)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]


def _cargo(*args):
    subprocess.run(["cargo", *args], cwd=ROOT, check=True, stdout=sys.stderr)


@pytest.fixture(scope="session")
def torqued_bin() -> Path:
    explicit = os.environ.get("TORQUED_BIN")
    if explicit:
        return Path(explicit)
    path = ROOT / "target" / "release" / "torqued"
    if not path.exists():
        _cargo("build", "--release", "--locked")
    return path


def _serve(torqued_bin, *args):
    """Starts `torqued serve` on an ephemeral loopback port; yields its address, then stops it
    with SIGTERM and checks it exited cleanly."""
    proc = subprocess.Popen([str(torqued_bin), "serve", "--listen", "127.0.0.1:0", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    prefix = "torqued serve: listening on "
    if not line.startswith(prefix):
        proc.kill()
        raise RuntimeError(f"torqued serve did not start: {line!r} {proc.stderr.read()}")
    yield line[len(prefix):].strip()
    proc.terminate()
    assert proc.wait(timeout=10) == 0, proc.stderr.read()


@pytest.fixture()
def server(torqued_bin):
    """The address of a fresh server without authentication."""
    yield from _serve(torqued_bin)


TOKENS = {"lab-a": "python-test-token-a-0123456789", "lab-b": "python-test-token-b-0123456789"}


@pytest.fixture()
def token_server(torqued_bin, tmp_path):
    """The address of a fresh server that requires the bearer tokens in TOKENS."""
    config = tmp_path / "torqued.toml"
    config.write_text("".join(f'[[tokens]]\nprincipal = "{p}"\ntoken = "{t}"\n\n' for p, t in TOKENS.items()))
    yield from _serve(torqued_bin, "--config", str(config))


@pytest.fixture()
def experiment_server(torqued_bin, tmp_path):
    """The address of a fresh server with an experiment store in a temporary directory."""
    yield from _serve(torqued_bin, "--data-dir", str(tmp_path / "data"), "--experiment-workers", "1")


@pytest.fixture(scope="session")
def rust_golden(tmp_path_factory) -> dict:
    """Torques computed by the Rust library for a fixed sample sequence."""
    out = tmp_path_factory.mktemp("golden") / "session_golden.json"
    profile = os.environ.get("TORQUED_CARGO_PROFILE", "release")
    _cargo("run", "--profile", profile, "--locked", "--quiet", "--example", "session_golden", "--",
           str(out))
    return json.loads(out.read_text())


@pytest.fixture()
def unix_server(torqued_bin, tmp_path):
    """A fresh server on loopback TCP and on a Unix socket: (the socket's path, its gRPC
    address)."""
    path = tmp_path / "torqued.sock"
    for _ in _serve(torqued_bin, "--listen", f"unix:{path}"):
        yield str(path), f"unix:{path}"
