"""Python client for torqued: open a controller session, stream joint states, get torques.

    import torqued
    with torqued.Client("127.0.0.1:50051") as client:
        session = client.create_session(trajectory=torqued.sinusoid([0.5, 0.4, 0.6, 0.8], 0.25))
        with client.control(session.id) as stream:
            torque = stream.step(seq=0, t_s=0.0, q_rad=[0.0] * 4, qd_rad_s=[0.0] * 4)
            print(torque.tau_nm)

Several arms on one clock, one message per tick (``client.control_batch([id_a, id_b])``,
``stream.step(seq, [(t_s, q_a, qd_a), (t_s, q_b, qd_b)])``: a list of torques back).

Experiments (a server started with ``--data-dir``)::

    e = client.submit_experiment(torqued.experiment_spec("compare", duration_s=2.0))
    client.wait_experiment(e.id, progress=lambda x: print(f"{x.progress_percent:.0f} %"))
    for table in client.experiment_results(e.id).tables:
        print(table.title, [(r.name, list(r.cells)) for r in table.rows])

On the server's host, ``torqued.FramedStream(socket_path, session.id)`` drives a session over
the server's Unix socket without HTTP/2 (docs/frames.md): the same answers, a shorter round trip;
``torqued.FramedBatch(socket_path, [id, ...])`` drives several, as ``client.control_batch`` does.

The generated messages and stubs are in ``torqued.v1.control_pb2`` and
``torqued.v1.control_pb2_grpc`` for anything the helper does not cover.
"""

from .client import (
    BatchStream,
    Client,
    ControlStream,
    Rejected,
    SessionInfo,
    Torque,
    TorquedError,
    experiment_spec,
    minimum_jerk,
    sinusoid,
    waypoints,
)
from .frames import FramedBatch, FramedStream

__all__ = [
    "BatchStream",
    "Client",
    "ControlStream",
    "FramedBatch",
    "FramedStream",
    "Rejected",
    "SessionInfo",
    "Torque",
    "TorquedError",
    "experiment_spec",
    "minimum_jerk",
    "sinusoid",
    "waypoints",
]
