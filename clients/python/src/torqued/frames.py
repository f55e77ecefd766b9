"""The framed Control stream (docs/frames.md): one session (``FramedStream``) or a batch of them
(``FramedBatch``) driven over the server's Unix socket without HTTP/2, for a client on the
server's host. The same messages and answers as a Control stream (``Client.control``) or a
ControlBatch stream (``Client.control_batch``), to the bit; sessions are created over gRPC as
usual::

    import torqued
    with torqued.Client("unix:/run/torqued/torqued.sock") as client:
        session = client.create_session()
        with torqued.FramedStream("/run/torqued/torqued.sock", session.id) as stream:
            torque = stream.step(seq=0, t_s=0.0, q_rad=[0.0] * 4, qd_rad_s=[0.0] * 4)

Written from the format alone (``MAGIC``, then frames of a 4-byte little-endian body length, a
kind byte and a protobuf body), so it is also a second implementation of it.
"""

from __future__ import annotations

import socket
import struct
from typing import Optional, Sequence

import grpc

from torqued.v1 import control_pb2 as pb

from .client import Rejected, Torque, TorquedError, _torque, batch_answers, batch_samples, trajectory_update

MAGIC = b"TQFRAME1"
OPEN, REQUEST, RESPONSE, STATUS, BATCH_REQUEST, BATCH_RESPONSE = 1, 2, 3, 4, 5, 6
_HEADER = struct.Struct("<IB")
_CODES = {c.value[0]: c for c in grpc.StatusCode}


class _Framed:
    """A framed connection: the magic and a FrameOpen out, then frames both ways."""

    def __init__(self, path: str, open_msg: pb.FrameOpen, timeout_s: float):
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.settimeout(timeout_s)
        self._sock.connect(path)
        self._buf = bytearray()
        self.events: list = []
        self._send(OPEN, open_msg, prefix=MAGIC)

    def _send(self, kind: int, msg, prefix: bytes = b"") -> None:
        body = msg.SerializeToString()
        self._sock.sendall(prefix + _HEADER.pack(len(body), kind) + body)

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self._sock.recv(65536)
            if not chunk:
                raise TorquedError("the server closed the framed stream", code=grpc.StatusCode.UNAVAILABLE)
            self._buf += chunk
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def _frame(self, want: int, message_type):
        """The next frame, which must be of kind ``want``, as ``message_type``; a FrameStatus is
        raised as ``TorquedError`` with its code and field."""
        length, kind = _HEADER.unpack(self._read(_HEADER.size))
        body = self._read(length)
        if kind == STATUS:
            s = pb.FrameStatus.FromString(body)
            raise TorquedError(s.message, code=_CODES.get(s.code), field=s.field or None)
        if kind != want:
            raise TorquedError(f"the server sent a frame of kind {kind}")
        return message_type.FromString(body)

    def _opened(self):
        """The open's answer; the socket is closed when it is a refusal."""
        try:
            return self._next()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Ends the stream; the server keeps the session(s) for a re-attach."""
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class FramedStream(_Framed):
    """One attached framed Control stream, driven in lockstep like ``ControlStream``:
    trajectory-end and warning events are collected in ``events``. A ``FrameStatus`` from the
    server (it ended the stream) is raised as ``TorquedError`` with its code and field."""

    def __init__(self, path: str, session_id: str, token: str = "", timeout_s: float = 10.0):
        super().__init__(path, pb.FrameOpen(token=token, session_id=session_id), timeout_s)
        first = self._opened()
        if not first.HasField("attached"):
            raise TorquedError(f"expected an attach confirmation, got {first}")
        self.session = first.attached.session

    def _next(self) -> pb.ControlResponse:
        return self._frame(RESPONSE, pb.ControlResponse)

    def step(self, seq: int, t_s: float, q_rad: Sequence[float], qd_rad_s: Optional[Sequence[float]] = None,
             restart: bool = False) -> Torque:
        """Sends one state sample and returns its torque; raises ``Rejected`` if refused."""
        self._send(REQUEST, pb.ControlRequest(state=pb.StateSample(
            seq=seq, t_s=t_s, q_rad=list(q_rad), qd_rad_s=list(qd_rad_s or []), restart=restart)))
        while True:
            r = self._next()
            if r.HasField("torque"):
                return _torque(r.torque)
            if r.HasField("event"):
                e = r.event
                if e.kind in (pb.EVENT_KIND_SAMPLE_REJECTED, pb.EVENT_KIND_UPDATE_REJECTED):
                    raise Rejected(e.field, e.message, e.seq)
                self.events.append(e)

    def update_trajectory(self, trajectory: pb.Trajectory, splice_at_s: Optional[float] = None,
                          blend_s: float = 0.2) -> None:
        """As ``ControlStream.update_trajectory``: a refusal arrives from the next ``step``."""
        self._send(REQUEST, pb.ControlRequest(trajectory=trajectory_update(trajectory, splice_at_s, blend_s)))


class FramedBatch(_Framed):
    """Several sessions on one framed connection, as ``BatchStream`` drives them over gRPC: each
    ``step`` sends one sample per session in one frame and returns their answers from one
    (docs/frames.md, *Batch open*). Trajectory-end events are collected in ``events`` as
    ``(session index, event)``."""

    def __init__(self, path: str, session_ids: Sequence[str], token: str = "", timeout_s: float = 10.0):
        super().__init__(path, pb.FrameOpen(token=token, session_ids=list(session_ids)), timeout_s)
        first = self._opened()
        if not first.HasField("attached"):
            raise TorquedError(f"expected an attach confirmation, got {first}")
        self.sessions = list(first.attached.sessions)

    def _next(self) -> pb.BatchResponse:
        return self._frame(BATCH_RESPONSE, pb.BatchResponse)

    def step(self, seq: int, states: Sequence[tuple]) -> list:
        """As ``BatchStream.step``: ``states[i] = (t_s, q_rad, qd_rad_s)`` for the i-th attached
        session; one ``Torque`` or ``Rejected`` per session, in order."""
        samples = batch_samples(seq, states, len(self.sessions))
        self._send(BATCH_REQUEST, pb.BatchRequest(samples=pb.SampleBatch(samples=samples)))
        while True:
            r = self._next()
            # A reply batch about other samples (a refused trajectory update's) is skipped.
            if r.HasField("replies") and any(
                    (x.HasField("torque") and x.torque.seq == seq)
                    or (x.HasField("event") and x.event.kind == pb.EVENT_KIND_SAMPLE_REJECTED and x.event.seq == seq)
                    for x in r.replies.replies):
                return batch_answers(r.replies, self.events)

    def update_trajectory(self, session: int, trajectory: pb.Trajectory) -> None:
        """Replaces the reference of the ``session``-th attached session from its next sample."""
        update = pb.BatchTrajectoryUpdate(session=session, update=trajectory_update(trajectory))
        self._send(BATCH_REQUEST, pb.BatchRequest(trajectory=update))
