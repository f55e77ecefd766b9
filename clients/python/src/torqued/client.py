"""A thin typed layer over the generated torqued.v1 stubs."""

from __future__ import annotations

import queue
import re
from dataclasses import dataclass
from typing import Iterator, Optional, Sequence

import grpc

from torqued.v1 import control_pb2 as pb
from torqued.v1 import control_pb2_grpc as pb_grpc
from torqued.v1 import experiment_pb2 as xpb
from torqued.v1 import experiment_pb2_grpc as xpb_grpc



def _choices(enum, prefix: str, sep: str = "_") -> dict:
    """The generated enum's values by their names as the helpers take them (``UNSPECIFIED``
    left out): ``CONTROLLER_KIND_FONTSM_STA`` → ``"fontsm_sta"``, with ``sep="-"``
    ``SESSION_START_FROM_STATE`` → ``"from-state"``. From the stubs, so a new value in the proto
    is a new choice here with no hand-written table to forget."""
    out = {}
    for name, value in enum.items():
        short = name[len(prefix):]
        if short != "UNSPECIFIED":
            out[short.lower().replace("_", sep)] = value
    return out


_KINDS = _choices(pb.ControllerKind, "CONTROLLER_KIND_")
_VELOCITY = _choices(pb.VelocitySource, "VELOCITY_SOURCE_")
_START = _choices(pb.SessionStart, "SESSION_START_", sep="-")
_SENSORS = _choices(xpb.SensorKind, "SENSOR_KIND_")
_FINAL = {xpb.EXPERIMENT_STATE_SUCCEEDED, xpb.EXPERIMENT_STATE_FAILED, xpb.EXPERIMENT_STATE_CANCELLED}


def experiment_spec(name: str, *, controllers: Sequence[str] = ("dfontsm_sta", "fontsm_sta", "fontsm"),
                    gains: str = "paper-sim", case: str = "paper-benchmark", duration_s: float = 0.0,
                    sensor: str = "ideal", repetitions: int = 1, priority: int = 0,
                    model: str = "paper-arm", not_before_unix_ms: int = 0,
                    target: str = "sim") -> xpb.ExperimentSpec:
    """A spec: each controller with the gain preset ``gains`` (paper-sim or paper-experiment)
    on a preset ``case``, on the simulated arm (``target="sim"``, with ``sensor``) or on an arm
    served by an edge agent (``target`` = its name; the arm has its own sensors). For anything
    else (explicit gains, custom trajectories, mismatch, disturbances) build
    ``torqued.v1.experiment_pb2.ExperimentSpec`` yourself."""
    for c in controllers:
        if c not in _KINDS:
            raise ValueError(f"controller must be one of {sorted(_KINDS)}, got {c!r}")
    if sensor not in _SENSORS:
        raise ValueError(f"sensor must be one of {sorted(_SENSORS)}, got {sensor!r}")
    if target != "sim" and sensor != "ideal":
        raise ValueError(f"sensor applies to target 'sim' only; {target!r} is a real arm")
    spec = xpb.ExperimentSpec(
        name=name, target=target, model=pb.ArmModelSpec(preset=model),
        controllers=[pb.ControllerSpec(kind=_KINDS[c], preset=gains) for c in controllers],
        case=xpb.CaseSpec(preset=case), duration_s=duration_s,
        repetitions=repetitions, priority=priority, not_before_unix_ms=not_before_unix_ms,
    )
    if target == "sim":
        spec.sim.CopyFrom(xpb.SimSpec(sensor=_SENSORS[sensor]))
    return spec


class TorquedError(Exception):
    """An error reported by the server, or by this client about the server's answer.

    ``code``: the ``grpc.StatusCode`` (``None`` when the server answered but not as expected);
    ``field``: the path of the offending field (e.g. ``spec.controllers[1].preset``) when the
    server named one, else ``None``; ``message``: the reason. So a caller can tell
    ``PERMISSION_DENIED`` from ``INVALID_ARGUMENT`` and point at the field::

        except torqued.TorquedError as e:
            if e.code == grpc.StatusCode.INVALID_ARGUMENT and e.field == "control_period_s": ...
    """

    def __init__(self, message: str, code: Optional[grpc.StatusCode] = None,
                 field: Optional[str] = None):
        prefix = f"{code.name}: " if code is not None else ""
        where = f"{field}: " if field is not None else ""
        super().__init__(f"{prefix}{where}{message}")
        self.code = code
        self.field = field
        self.message = message


# The server's refusals read `field: reason`, the field a path like `a.b[2].c`.
_FIELD = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*(?:\[[0-9]+\])?(?:\.[A-Za-z_][A-Za-z0-9_]*(?:\[[0-9]+\])?)*): (.*)$",
                    re.DOTALL)


def _error(e: grpc.RpcError) -> TorquedError:
    """One ``grpc.RpcError`` as a ``TorquedError``: the code, and the field the server named —
    from the ``torqued-field`` trailer when it sent one, else from a ``field: reason`` message."""
    code = e.code() if hasattr(e, "code") else None
    details = (e.details() if hasattr(e, "details") else None) or str(e)
    field = None
    trailers = e.trailing_metadata() if hasattr(e, "trailing_metadata") else None
    for key, value in trailers or ():
        if key == "torqued-field":
            field = value
    m = _FIELD.match(details)
    if m and (field is None or m.group(1) == field):
        field, details = m.group(1), m.group(2)
    return TorquedError(details, code=code, field=field)


class Rejected(TorquedError):
    """A state sample or trajectory update was refused; the session is unchanged."""

    def __init__(self, field: str, message: str, seq: int):
        super().__init__(message, code=None, field=field)
        self.seq = seq


@dataclass(frozen=True)
class SessionInfo:
    id: str
    model_name: str
    dof: int
    control_period_s: float
    warnings: tuple


@dataclass(frozen=True)
class Torque:
    """One torque command. Never apply it after ``deadline_s`` (your clock)."""

    seq: int
    t_s: float
    tau_nm: tuple
    deadline_s: float
    e_rad: tuple
    s: tuple
    k_star: tuple
    clipped: tuple
    missed_periods: int


def sinusoid(amplitudes_rad: Sequence[float], frequency_hz: float, phases_rad: Optional[Sequence[float]] = None,
             offsets_rad: Optional[Sequence[float]] = None) -> pb.Trajectory:
    """q_j(t) = offset_j + amplitude_j sin(2π f t + phase_j)."""
    n = len(amplitudes_rad)
    phases = phases_rad or [0.0] * n
    offsets = offsets_rad or [0.0] * n
    return pb.Trajectory(sinusoid=pb.Sinusoid(joints=[
        pb.SineJoint(amplitude_rad=a, frequency_hz=frequency_hz, phase_rad=p, offset_rad=o)
        for a, p, o in zip(amplitudes_rad, phases, offsets)
    ]))


def waypoints(points: Sequence[tuple]) -> pb.Trajectory:
    """Quintic through ``(t_s, q_rad)`` points (velocities and accelerations filled in)."""
    return pb.Trajectory(waypoints=pb.Waypoints(points=[pb.Waypoint(t_s=t, q_rad=list(q)) for t, q in points]))


def minimum_jerk(from_rad: Sequence[float], to_rad: Sequence[float], start_s: float, duration_s: float) -> pb.Trajectory:
    return pb.Trajectory(minimum_jerk=pb.MinimumJerk(
        from_rad=list(from_rad), to_rad=list(to_rad), start_s=start_s, duration_s=duration_s))


class _Stream:
    """A bidirectional stream driven in lockstep: requests queued for gRPC's sending thread,
    answers read one at a time. Ending it (``close``, or leaving a ``with``) keeps the server's
    sessions for a re-attach."""

    def __init__(self):
        self._requests: "queue.Queue" = queue.Queue()
        self._responses: Iterator = iter(())

    def _request_iter(self) -> Iterator:
        while True:
            item = self._requests.get()
            if item is None:
                return
            yield item

    def _next(self):
        try:
            return next(self._responses)
        except grpc.RpcError as e:  # the stream ended with a status
            raise _error(e) from e
        except StopIteration as e:
            raise TorquedError("the server ended the stream") from e

    def close(self) -> None:
        """Ends the stream; the sessions stay and can be attached again."""
        self._requests.put(None)
        for _ in self._responses:  # drain until the server closes its side
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ControlStream(_Stream):
    """One attached Control stream, driven in lockstep: each ``step`` sends a sample and waits
    for its answer. Trajectory-end and warning events are collected in ``events``."""

    def __init__(self, stub: pb_grpc.ControlServiceStub, session_id: str, timeout_s: float,
                 metadata: tuple = ()):
        super().__init__()
        self._requests.put(pb.ControlRequest(attach=pb.Attach(session_id=session_id)))
        self._timeout_s = timeout_s
        self._responses = stub.Control(self._request_iter(), metadata=metadata)
        self.events: list = []
        first = self._next()
        if not first.HasField("attached"):
            raise TorquedError(f"expected an attach confirmation, got {first}")
        self.session = first.attached.session


    def step(self, seq: int, t_s: float, q_rad: Sequence[float], qd_rad_s: Optional[Sequence[float]] = None,
             restart: bool = False) -> Torque:
        """Sends one state sample and returns its torque; raises ``Rejected`` if refused.
        ``restart=True`` starts the session afresh at this sample (empty controller memory; a
        from-state session's reference from this state), e.g. when your arm is re-enabled."""
        self._requests.put(pb.ControlRequest(state=pb.StateSample(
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
        """Replaces the reference now, or splices it in at ``splice_at_s`` with a C² blend.
        A refusal arrives as ``Rejected`` from the next ``step``."""
        self._requests.put(pb.ControlRequest(trajectory=trajectory_update(trajectory, splice_at_s, blend_s)))



def trajectory_update(trajectory: pb.Trajectory, splice_at_s: Optional[float] = None,
                      blend_s: float = 0.2) -> pb.TrajectoryUpdate:
    """The update that replaces the reference now (``splice_at_s`` None) or splices it in at
    ``splice_at_s`` with a C² blend of ``blend_s``: what every stream's ``update_trajectory`` sends."""
    if splice_at_s is None:
        return pb.TrajectoryUpdate(trajectory=trajectory, mode=pb.UPDATE_MODE_REPLACE)
    return pb.TrajectoryUpdate(trajectory=trajectory, mode=pb.UPDATE_MODE_SPLICE,
                               splice_at_s=splice_at_s, blend_s=blend_s)


def batch_samples(seq: int, states: Sequence[tuple], sessions: int) -> list:
    """One tick's samples for a batch of ``sessions``: ``states[i] = (t_s, q_rad, qd_rad_s)``
    for the i-th attached session, all with ``seq``."""
    if len(states) != sessions:
        raise ValueError(f"states: one per attached session ({sessions}), got {len(states)}")
    return [pb.BatchSample(session=i, state=pb.StateSample(
        seq=seq, t_s=t_s, q_rad=list(q_rad), qd_rad_s=list(qd_rad_s or [])))
        for i, (t_s, q_rad, qd_rad_s) in enumerate(states)]


def batch_answers(replies: pb.ReplyBatch, events: list) -> list:
    """A ReplyBatch as one answer per sample, in order: a ``Torque`` or a ``Rejected``; other
    events (a trajectory's end) go to ``events`` as ``(session index, event)``."""
    answers: list = []
    for r in replies.replies:
        if r.HasField("torque"):
            answers.append(_torque(r.torque))
        elif r.event.kind in (pb.EVENT_KIND_SAMPLE_REJECTED, pb.EVENT_KIND_UPDATE_REJECTED):
            answers.append(Rejected(r.event.field, r.event.message, r.event.seq))
        else:
            events.append((r.session, r.event))
    return answers


def _torque(t: pb.TorqueCommand) -> Torque:
    d = t.diagnostics
    return Torque(t.seq, t.t_s, tuple(t.tau_nm), t.deadline_s, tuple(d.e_rad), tuple(d.s),
                  tuple(d.k_star), tuple(d.clipped), t.missed_periods)


class BatchStream(_Stream):
    """Several sessions on one ControlBatch stream, driven in lockstep: each ``step`` sends one
    sample per session in one message and returns their answers in one go. For several arms on
    one clock (a humanoid's two arms, a bank of simulated arms): the server's cost per message is
    paid once per tick instead of once per arm. Trajectory-end events are collected in
    ``events`` as ``(session index, event)``."""

    def __init__(self, stub: pb_grpc.ControlServiceStub, session_ids: Sequence[str], timeout_s: float,
                 metadata: tuple = ()):
        super().__init__()
        self._requests.put(pb.BatchRequest(attach=pb.BatchAttach(session_ids=list(session_ids))))
        self._responses = stub.ControlBatch(self._request_iter(), metadata=metadata)
        self.events: list = []
        first = self._next()
        if not first.HasField("attached"):
            raise TorquedError(f"expected an attach confirmation, got {first}")
        self.sessions = list(first.attached.sessions)


    def step(self, seq: int, states: Sequence[tuple]) -> list:
        """Sends one sample per session, ``states[i] = (t_s, q_rad, qd_rad_s)`` for the i-th
        attached session (``qd_rad_s`` may be None when the session estimates velocities), all
        with this ``seq``. Returns one answer per session, in order: a ``Torque``, or a
        ``Rejected`` (returned, not raised, so the other sessions' torques are not lost)."""
        samples = batch_samples(seq, states, len(self.sessions))
        self._requests.put(pb.BatchRequest(samples=pb.SampleBatch(samples=samples)))
        return batch_answers(self._next().replies, self.events)

    def update_trajectory(self, session: int, trajectory: pb.Trajectory) -> None:
        """Replaces the reference of the ``session``-th attached session from its next sample."""
        update = trajectory_update(trajectory)
        self._requests.put(pb.BatchRequest(trajectory=pb.BatchTrajectoryUpdate(session=session, update=update)))



class Client:
    """A connection to ``torqued serve``: ``address`` is ``HOST:PORT``, or ``unix:PATH`` for the
    server's Unix socket on this host.

    ``token``: the bearer token, when the server has ``[[tokens]]`` configured. TLS: pass
    ``root_certificates`` (PEM bytes of the CA that signed the server's certificate), and for
    mTLS also ``private_key`` and ``certificate_chain`` (PEM bytes); ``server_name`` overrides
    the name checked against the certificate."""

    def __init__(self, address: str = "127.0.0.1:50051", timeout_s: float = 10.0, *,
                 token: Optional[str] = None, root_certificates: Optional[bytes] = None,
                 private_key: Optional[bytes] = None, certificate_chain: Optional[bytes] = None,
                 server_name: Optional[str] = None):
        if root_certificates is None:
            if private_key is not None or certificate_chain is not None:
                raise ValueError("a client certificate needs TLS: pass root_certificates too")
            # gRPC's C core names a unix: target's authority after its path ("tmp%2Fx.sock"),
            # which HTTP/2 servers (h2, the server's) refuse as malformed: name it localhost.
            options = [("grpc.default_authority", "localhost")] if address.startswith("unix:") else []
            self._channel = grpc.insecure_channel(address, options=options)
        else:
            creds = grpc.ssl_channel_credentials(root_certificates, private_key, certificate_chain)
            options = [("grpc.ssl_target_name_override", server_name)] if server_name else []
            self._channel = grpc.secure_channel(address, creds, options=options)
        self._stub = pb_grpc.ControlServiceStub(self._channel)
        self._experiments = xpb_grpc.ExperimentServiceStub(self._channel)
        self._timeout_s = timeout_s
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()

    def _call(self, method, request):
        try:
            return method(request, timeout=self._timeout_s, metadata=self._metadata)
        except grpc.RpcError as e:
            raise _error(e) from e

    def create_session(self, *, model: str = "paper-arm", model_toml: Optional[str] = None,
                       controller: str = "dfontsm_sta", gains: str = "paper-sim",
                       control_period_s: float = 0.001, velocity: str = "client",
                       trajectory: Optional[pb.Trajectory] = None,
                       torque_limits_nm: Optional[Sequence[float]] = None,
                       start: Optional[str] = None, start_blend_s: float = 0.0) -> SessionInfo:
        """Creates a session. ``controller``: fontsm, fontsm_sta or dfontsm_sta; ``gains``:
        paper-sim or paper-experiment; ``velocity``: client or estimated. ``start``:
        ``"from-state"`` (the reference begins at the first sample's q and q̇ and blends into the
        trajectory over ``start_blend_s``, 0: 0.5 s, so the first torque is what holds that
        state) or ``"as-given"`` (the trajectory from its first sample, the paper's setting);
        ``None``: the server's default, as-given with a ``trajectory``, from-state without."""
        if controller not in _KINDS:
            raise ValueError(f"controller must be one of {sorted(_KINDS)}, got {controller!r}")
        if velocity not in _VELOCITY:
            raise ValueError(f"velocity must be one of {sorted(_VELOCITY)}, got {velocity!r}")
        if start is not None and start not in _START:
            raise ValueError(f"start must be one of {sorted(_START)} or None, got {start!r}")
        spec = pb.ArmModelSpec(toml=model_toml) if model_toml is not None else pb.ArmModelSpec(preset=model)
        req = pb.CreateSessionRequest(
            model=spec,
            controller=pb.ControllerSpec(kind=_KINDS[controller], preset=gains),
            control_period_s=control_period_s,
            velocity_source=_VELOCITY[velocity],
            torque_limits_nm=list(torque_limits_nm or []),
            start=_START[start] if start is not None else pb.SESSION_START_UNSPECIFIED,
            start_blend_s=start_blend_s,
        )
        if trajectory is not None:
            req.initial_trajectory.CopyFrom(trajectory)
        r = self._call(self._stub.CreateSession, req)
        s = r.session
        return SessionInfo(s.id, s.model_name, s.dof, s.control_period_s, tuple(r.warnings))

    def list_sessions(self) -> list:
        """The caller's own sessions (``torqued.v1.Session`` messages)."""
        return list(self._call(self._stub.ListSessions, pb.ListSessionsRequest()).sessions)

    def close_session(self, session_id: str) -> None:
        self._call(self._stub.CloseSession, pb.CloseSessionRequest(session_id=session_id))

    def control(self, session_id: str) -> ControlStream:
        """Attaches a Control stream to a session."""
        return ControlStream(self._stub, session_id, self._timeout_s, self._metadata)

    def control_batch(self, session_ids: Sequence[str]) -> BatchStream:
        """Attaches one ControlBatch stream to several sessions (1 to 64; all or none)."""
        return BatchStream(self._stub, session_ids, self._timeout_s, self._metadata)

    # -- Experiments (torqued serve --data-dir DIR) -----------------------------------------
    def submit_experiment(self, spec: xpb.ExperimentSpec) -> xpb.Experiment:
        """Queues an experiment (see ``experiment_spec``); a bad spec raises TorquedError
        with ``code`` INVALID_ARGUMENT and ``field`` e.g. ``spec.controllers[1].preset``."""
        return self._call(self._experiments.Submit, xpb.SubmitExperimentRequest(spec=spec))

    def get_experiment(self, experiment_id: str) -> xpb.Experiment:
        return self._call(self._experiments.Get, xpb.GetExperimentRequest(experiment_id=experiment_id))

    def list_experiments(self, state: Optional[str] = None, page_size: int = 50) -> list:
        """The caller's experiments, newest first (all pages). ``state``: queued, running,
        succeeded, failed or cancelled."""
        st = xpb.ExperimentState.Value(f"EXPERIMENT_STATE_{state.upper()}") if state else 0
        out, token = [], ""
        while True:
            page = self._call(self._experiments.List, xpb.ListExperimentsRequest(
                state=st, page_size=page_size, page_token=token))
            out.extend(page.experiments)
            token = page.next_page_token
            if not token:
                return out

    def cancel_experiment(self, experiment_id: str) -> xpb.Experiment:
        return self._call(self._experiments.Cancel, xpb.CancelExperimentRequest(experiment_id=experiment_id))

    def watch_experiment(self, experiment_id: str) -> Iterator[xpb.Experiment]:
        """The experiment now, then on every change, until it is finished."""
        try:
            for e in self._experiments.Watch(xpb.WatchExperimentRequest(experiment_id=experiment_id),
                                             metadata=self._metadata):
                yield e
                if e.state in _FINAL:
                    return
        except grpc.RpcError as e:
            raise _error(e) from e

    def wait_experiment(self, experiment_id: str, progress=None) -> xpb.Experiment:
        """Follows the experiment to its end; ``progress(experiment)`` is called on each change.
        Raises TorquedError unless it succeeded."""
        last = None
        for last in self.watch_experiment(experiment_id):
            if progress is not None:
                progress(last)
        if last is None or last.state != xpb.EXPERIMENT_STATE_SUCCEEDED:
            state = xpb.ExperimentState.Name(last.state) if last is not None else "no answer"
            raise TorquedError(f"{experiment_id}: {state} {last.reason if last is not None else ''}")
        return last

    def experiment_results(self, experiment_id: str) -> xpb.ExperimentResults:
        """Per run its metrics, and the paper's tables (``results.tables``)."""
        return self._call(self._experiments.Results, xpb.ResultsRequest(experiment_id=experiment_id))

    def experiment_series(self, experiment_id: str, run_index: int) -> str:
        """One run's time series as CSV text (header line first)."""
        try:
            chunks = self._experiments.Series(
                xpb.SeriesRequest(experiment_id=experiment_id, run_index=run_index),
                timeout=self._timeout_s * 6, metadata=self._metadata)
            return b"".join(c.data for c in chunks).decode()
        except grpc.RpcError as e:
            raise _error(e) from e

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
