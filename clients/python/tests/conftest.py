"""Starts a real `torqued serve` process on an ephemeral loopback port for the tests.

The binary is $TORQUED_BIN, or target/release/torqued of this repository (built with cargo if
missing)."""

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


@pytest.fixture()
def server(torqued_bin):
    """The address of a fresh server; stopped with SIGTERM afterwards."""
    proc = subprocess.Popen([str(torqued_bin), "serve", "--listen", "127.0.0.1:0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    prefix = "torqued serve: listening on "
    if not line.startswith(prefix):
        proc.kill()
        raise RuntimeError(f"torqued serve did not start: {line!r} {proc.stderr.read()}")
    yield line[len(prefix):].strip()
    proc.terminate()
    assert proc.wait(timeout=10) == 0, proc.stderr.read()


@pytest.fixture(scope="session")
def rust_golden(tmp_path_factory) -> dict:
    """Torques computed by the Rust library for a fixed sample sequence."""
    out = tmp_path_factory.mktemp("golden") / "session_golden.json"
    _cargo("run", "--release", "--locked", "--quiet", "--example", "session_golden", "--", str(out))
    return json.loads(out.read_text())
