"""The Python client against a real `torqued serve`."""

import math
import struct

import pytest

import torqued


def bits(x: float) -> str:
    return struct.pack(">d", x).hex()


def test_torques_are_bit_identical_to_the_rust_library(server, rust_golden):
    with torqued.Client(server) as client:
        session = client.create_session(controller="dfontsm_sta", gains="paper-sim",
                                        trajectory=torqued.sinusoid([0.5, 0.4, 0.6, 0.8], 0.25))
        assert len(session.warnings) == 4  # the paper-sim gains break Section 4's condition
        with client.control(session.id) as stream:
            for sample, want in zip(rust_golden["samples"], rust_golden["tau_bits"]):
                torque = stream.step(sample["seq"], sample["t_s"], sample["q_rad"], sample["qd_rad_s"])
                assert torque.seq == sample["seq"]
                assert [bits(x) for x in torque.tau_nm] == want, f"sample {sample['seq']}"
    assert len(rust_golden["samples"]) == 500


def test_a_rejected_sample_names_the_field_and_changes_nothing(server):
    with torqued.Client(server) as client:
        ids = [client.create_session(trajectory=torqued.sinusoid([0.5, 0.4, 0.6, 0.8], 0.25)).id for _ in range(2)]
        with client.control(ids[0]) as a, client.control(ids[1]) as b:
            q, qd = [0.01, 0.0, 0.0, 0.0], [0.0] * 4
            a.step(0, 0.0, q, qd)
            b.step(0, 0.0, q, qd)
            with pytest.raises(torqued.Rejected) as err:
                a.step(1, 0.001, [0.0] * 3, qd)
            assert err.value.field == "state.q_rad" and err.value.seq == 1
            with pytest.raises(torqued.Rejected) as err:
                a.step(2, 0.001, [0.0, math.nan, 0.0, 0.0], qd)
            assert err.value.field == "state.q_rad[1]"
            # Both sessions saw the same accepted samples: the same torque, to the bit.
            assert a.step(3, 0.001, q, qd).tau_nm == b.step(3, 0.001, q, qd).tau_nm


def test_estimated_velocities_and_a_trajectory_update(server):
    with torqued.Client(server) as client:
        session = client.create_session(velocity="estimated")
        with client.control(session.id) as stream:
            first = stream.step(0, 0.0, [0.0] * 4)
            assert len(first.tau_nm) == 4 and all(math.isfinite(x) for x in first.tau_nm)
            stream.update_trajectory(torqued.minimum_jerk([0.0] * 4, [0.2] * 4, 0.0, 1.0), splice_at_s=0.01)
            for k in range(1, 100):
                torque = stream.step(k, k * 1e-3, [0.0] * 4)
                assert torque.missed_periods == 0
            assert torque.e_rad[0] > 0.0  # the reference moved away from the held q = 0


def test_the_example_starts_from_the_state_without_a_kick(server):
    # track_sinusoid.py's first sample: the arm lags the sinusoid by 10 ms, at its speed.
    amplitudes = (0.5, 0.4, 0.6, 0.8)
    w = 2 * math.pi * 0.25
    q = [a * math.sin(-w * 0.01) for a in amplitudes]
    qd = [a * w * math.cos(-w * 0.01) for a in amplitudes]
    first = {}
    with torqued.Client(server) as client:
        for start in ("as-given", "from-state"):
            session = client.create_session(trajectory=torqued.sinusoid(list(amplitudes), 0.25), start=start)
            with client.control(session.id) as stream:
                first[start] = stream.step(0, 0.0, q, qd)
        with pytest.raises(ValueError):
            client.create_session(start="bumpy")
    # As given, D^0.9 of the 10 ms lag kicks joint 1 to 192 N·m; from the state, e = ė = 0 and
    # the torque is what holds the arm (joint 2 carries its weight, ~24.5 N·m).
    assert first["as-given"].tau_nm[0] > 150.0
    assert max(abs(e) for e in first["from-state"].e_rad) < 1e-12
    assert abs(first["from-state"].tau_nm[0]) < 1.0 and 20.0 < first["from-state"].tau_nm[1] < 30.0


def test_the_example_script_prints_a_first_torque_without_a_kick(server):
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "examples" / "track_sinusoid.py"
    out = subprocess.run([sys.executable, str(script), server], capture_output=True, text=True, timeout=120,
                         check=True).stdout
    line = next(l for l in out.splitlines() if l.startswith("t = 0.00 s"))
    first = [float(x) for x in line.split("tau =")[1].split("N·m")[0].split()]
    assert max(abs(x) for x in first) < 30.0, line


def test_bad_sessions_are_refused_with_the_field(server):
    import grpc

    with torqued.Client(server) as client:
        with pytest.raises(torqued.TorquedError, match="model.preset") as err:
            client.create_session(model="no-such-arm")
        # One exception type, with the code and the field a caller can act on.
        assert err.value.code == grpc.StatusCode.INVALID_ARGUMENT
        assert err.value.field == "model.preset", err.value
        assert "no-such-arm" in err.value.message
        with pytest.raises(torqued.TorquedError) as err:
            client.create_session(control_period_s=-1.0)
        assert (err.value.code, err.value.field) == (grpc.StatusCode.INVALID_ARGUMENT, "control_period_s")
        with pytest.raises(ValueError):
            client.create_session(controller="pid")


def test_the_helpers_choices_come_from_the_generated_enums():
    from torqued.v1 import control_pb2 as pb

    # Every kind the proto has (but UNSPECIFIED) is a choice, with no table written by hand.
    kinds = [n for n in pb.ControllerKind.keys() if not n.endswith("UNSPECIFIED")]
    assert sorted(torqued.client._KINDS.values()) == sorted(pb.ControllerKind.Value(n) for n in kinds)
    assert torqued.client._KINDS["dfontsm_sta"] == pb.CONTROLLER_KIND_DFONTSM_STA
    assert torqued.client._START == {"from-state": pb.SESSION_START_FROM_STATE,
                                     "as-given": pb.SESSION_START_AS_GIVEN}


def test_tokens_are_required_and_sessions_belong_to_their_principal(token_server):
    from conftest import TOKENS

    with torqued.Client(token_server) as anonymous:
        with pytest.raises(torqued.TorquedError, match="UNAUTHENTICATED") as err:
            anonymous.create_session()
        import grpc
        assert err.value.code == grpc.StatusCode.UNAUTHENTICATED
    with torqued.Client(token_server, token=TOKENS["lab-a"]) as a, \
            torqued.Client(token_server, token=TOKENS["lab-b"]) as b:
        session = a.create_session(trajectory=torqued.sinusoid([0.5, 0.4, 0.6, 0.8], 0.25))
        assert [s.id for s in a.list_sessions()] == [session.id]
        assert b.list_sessions() == []
        with pytest.raises(torqued.TorquedError, match="PERMISSION_DENIED") as err:
            b.close_session(session.id)
        assert err.value.code == grpc.StatusCode.PERMISSION_DENIED, err.value
        with a.control(session.id) as stream:
            assert len(stream.step(0, 0.0, [0.0] * 4, [0.0] * 4).tau_nm) == 4


def test_a_batch_stream_answers_each_session_as_its_own_stream_would(server):
    with torqued.Client(server) as client:
        traj = torqued.sinusoid([0.5, 0.4, 0.6, 0.8], 0.25)
        batched = [client.create_session(trajectory=traj).id for _ in range(2)]
        alone = [client.create_session(trajectory=traj).id for _ in range(2)]
        with client.control_batch(batched) as batch, client.control(alone[0]) as a, client.control(alone[1]) as b:
            assert [s.id for s in batch.sessions] == batched
            for k in range(50):
                t = k * 1e-3
                states = [(t, [0.1 * i + 0.2 * t] * 4, [0.2] * 4) for i in range(2)]
                got = batch.step(k, states)
                want = [s.step(k, *states[i]) for i, s in enumerate((a, b))]
                assert [[bits(x) for x in g.tau_nm] for g in got] == [[bits(x) for x in w.tau_nm] for w in want]
            # A refused sample comes back in its place; the other session's torque is not lost.
            got = batch.step(50, [(0.05, [0.0] * 3, [0.0] * 4), (0.05, [0.0] * 4, [0.0] * 4)])
            assert isinstance(got[0], torqued.Rejected) and got[0].field == "state.q_rad"
            assert isinstance(got[1], torqued.Torque) and got[1].seq == 50
        with pytest.raises(torqued.TorquedError) as err:
            client.control_batch([batched[0], batched[0]])
        assert "attach.session_ids[1]" in str(err.value)


def test_a_framed_stream_gives_the_rust_librarys_torques_bit_for_bit(unix_server, rust_golden):
    """This client's framing is written from docs/frames.md alone: a second implementation of the
    format, against the server's, with the Rust library's torques as the reference."""
    path, address = unix_server
    with torqued.Client(address) as client:
        session = client.create_session(controller="dfontsm_sta", gains="paper-sim",
                                        trajectory=torqued.sinusoid([0.5, 0.4, 0.6, 0.8], 0.25))
        with torqued.FramedStream(path, session.id) as stream:
            assert stream.session.id == session.id
            for sample, want in zip(rust_golden["samples"], rust_golden["tau_bits"]):
                torque = stream.step(sample["seq"], sample["t_s"], sample["q_rad"], sample["qd_rad_s"])
                assert torque.seq == sample["seq"]
                assert [bits(x) for x in torque.tau_nm] == want, f"sample {sample['seq']}"
            # A refused sample names its field and changes nothing.
            with pytest.raises(torqued.Rejected) as err:
                stream.step(500, 0.5, [0.0] * 3, [0.0] * 4)
            assert err.value.field == "state.q_rad"


def test_a_framed_stream_is_refused_with_the_code_and_the_part_at_fault(unix_server):
    import grpc
    path, address = unix_server
    with pytest.raises(torqued.TorquedError) as err:
        torqued.FramedStream(path, "no-such-session")
    assert err.value.code == grpc.StatusCode.NOT_FOUND and err.value.field == "open.session_id"
    with torqued.Client(address) as client:
        session = client.create_session()
        with torqued.FramedStream(path, session.id):
            # One stream at a time holds a session, whichever transport.
            with pytest.raises(torqued.TorquedError) as err:
                client.control(session.id).step(0, 0.0, [0.0] * 4, [0.0] * 4)
            assert err.value.code == grpc.StatusCode.FAILED_PRECONDITION


def test_a_framed_batch_answers_as_a_batch_stream_does_bit_for_bit(unix_server):
    """The batch framing, written from docs/frames.md: the same samples through a framed batch
    and a ControlBatch stream give the same torques to the bit, a refusal in its place."""
    import grpc
    path, address = unix_server
    with torqued.Client(address) as client:
        traj = torqued.sinusoid([0.5, 0.4, 0.6, 0.8], 0.25)
        framed_ids = [client.create_session(trajectory=traj).id for _ in range(2)]
        grpc_ids = [client.create_session(trajectory=traj).id for _ in range(2)]
        with pytest.raises(torqued.TorquedError) as err:
            torqued.FramedBatch(path, [framed_ids[0], "no-such-session"])
        assert err.value.code == grpc.StatusCode.NOT_FOUND and err.value.field == "open.session_ids[1]"
        # The refused open took nothing: both sessions attach now.
        with torqued.FramedBatch(path, framed_ids) as framed, client.control_batch(grpc_ids) as batch:
            assert [s.id for s in framed.sessions] == framed_ids
            for k in range(50):
                t = k * 1e-3
                states = [(t, [0.1 * i + 0.2 * t] * 4, [0.2] * 4) for i in range(2)]
                got, want = framed.step(k, states), batch.step(k, states)
                assert [[bits(x) for x in g.tau_nm] for g in got] == [[bits(x) for x in w.tau_nm] for w in want]
            got = framed.step(50, [(0.05, [0.0] * 3, [0.0] * 4), (0.05, [0.0] * 4, [0.0] * 4)])
            assert isinstance(got[0], torqued.Rejected) and got[0].field == "state.q_rad"
            assert isinstance(got[1], torqued.Torque) and got[1].seq == 50
