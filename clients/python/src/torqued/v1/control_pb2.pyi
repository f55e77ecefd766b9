from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SessionStart(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SESSION_START_UNSPECIFIED: _ClassVar[SessionStart]
    SESSION_START_FROM_STATE: _ClassVar[SessionStart]
    SESSION_START_AS_GIVEN: _ClassVar[SessionStart]

class ControllerKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CONTROLLER_KIND_UNSPECIFIED: _ClassVar[ControllerKind]
    CONTROLLER_KIND_FONTSM: _ClassVar[ControllerKind]
    CONTROLLER_KIND_FONTSM_STA: _ClassVar[ControllerKind]
    CONTROLLER_KIND_DFONTSM_STA: _ClassVar[ControllerKind]

class VelocitySource(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    VELOCITY_SOURCE_UNSPECIFIED: _ClassVar[VelocitySource]
    VELOCITY_SOURCE_CLIENT: _ClassVar[VelocitySource]
    VELOCITY_SOURCE_ESTIMATED: _ClassVar[VelocitySource]

class SessionState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SESSION_STATE_UNSPECIFIED: _ClassVar[SessionState]
    SESSION_STATE_IDLE: _ClassVar[SessionState]
    SESSION_STATE_ATTACHED: _ClassVar[SessionState]

class UpdateMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    UPDATE_MODE_UNSPECIFIED: _ClassVar[UpdateMode]
    UPDATE_MODE_REPLACE: _ClassVar[UpdateMode]
    UPDATE_MODE_SPLICE: _ClassVar[UpdateMode]

class EventKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    EVENT_KIND_UNSPECIFIED: _ClassVar[EventKind]
    EVENT_KIND_WARNING: _ClassVar[EventKind]
    EVENT_KIND_TRAJECTORY_END: _ClassVar[EventKind]
    EVENT_KIND_SAMPLE_REJECTED: _ClassVar[EventKind]
    EVENT_KIND_UPDATE_REJECTED: _ClassVar[EventKind]
SESSION_START_UNSPECIFIED: SessionStart
SESSION_START_FROM_STATE: SessionStart
SESSION_START_AS_GIVEN: SessionStart
CONTROLLER_KIND_UNSPECIFIED: ControllerKind
CONTROLLER_KIND_FONTSM: ControllerKind
CONTROLLER_KIND_FONTSM_STA: ControllerKind
CONTROLLER_KIND_DFONTSM_STA: ControllerKind
VELOCITY_SOURCE_UNSPECIFIED: VelocitySource
VELOCITY_SOURCE_CLIENT: VelocitySource
VELOCITY_SOURCE_ESTIMATED: VelocitySource
SESSION_STATE_UNSPECIFIED: SessionState
SESSION_STATE_IDLE: SessionState
SESSION_STATE_ATTACHED: SessionState
UPDATE_MODE_UNSPECIFIED: UpdateMode
UPDATE_MODE_REPLACE: UpdateMode
UPDATE_MODE_SPLICE: UpdateMode
EVENT_KIND_UNSPECIFIED: EventKind
EVENT_KIND_WARNING: EventKind
EVENT_KIND_TRAJECTORY_END: EventKind
EVENT_KIND_SAMPLE_REJECTED: EventKind
EVENT_KIND_UPDATE_REJECTED: EventKind

class CreateSessionRequest(_message.Message):
    __slots__ = ("model", "controller", "control_period_s", "torque_limits_nm", "velocity_source", "initial_trajectory", "deadline_offset_s", "start", "start_blend_s")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    CONTROLLER_FIELD_NUMBER: _ClassVar[int]
    CONTROL_PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    TORQUE_LIMITS_NM_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_SOURCE_FIELD_NUMBER: _ClassVar[int]
    INITIAL_TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_OFFSET_S_FIELD_NUMBER: _ClassVar[int]
    START_FIELD_NUMBER: _ClassVar[int]
    START_BLEND_S_FIELD_NUMBER: _ClassVar[int]
    model: ArmModelSpec
    controller: ControllerSpec
    control_period_s: float
    torque_limits_nm: _containers.RepeatedScalarFieldContainer[float]
    velocity_source: VelocitySource
    initial_trajectory: Trajectory
    deadline_offset_s: float
    start: SessionStart
    start_blend_s: float
    def __init__(self, model: _Optional[_Union[ArmModelSpec, _Mapping]] = ..., controller: _Optional[_Union[ControllerSpec, _Mapping]] = ..., control_period_s: _Optional[float] = ..., torque_limits_nm: _Optional[_Iterable[float]] = ..., velocity_source: _Optional[_Union[VelocitySource, str]] = ..., initial_trajectory: _Optional[_Union[Trajectory, _Mapping]] = ..., deadline_offset_s: _Optional[float] = ..., start: _Optional[_Union[SessionStart, str]] = ..., start_blend_s: _Optional[float] = ...) -> None: ...

class CreateSessionResponse(_message.Message):
    __slots__ = ("session", "warnings")
    SESSION_FIELD_NUMBER: _ClassVar[int]
    WARNINGS_FIELD_NUMBER: _ClassVar[int]
    session: Session
    warnings: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, session: _Optional[_Union[Session, _Mapping]] = ..., warnings: _Optional[_Iterable[str]] = ...) -> None: ...

class ArmModelSpec(_message.Message):
    __slots__ = ("preset", "toml")
    PRESET_FIELD_NUMBER: _ClassVar[int]
    TOML_FIELD_NUMBER: _ClassVar[int]
    preset: str
    toml: str
    def __init__(self, preset: _Optional[str] = ..., toml: _Optional[str] = ...) -> None: ...

class ControllerSpec(_message.Message):
    __slots__ = ("kind", "preset", "fontsm", "fontsm_sta", "dfontsm_sta")
    KIND_FIELD_NUMBER: _ClassVar[int]
    PRESET_FIELD_NUMBER: _ClassVar[int]
    FONTSM_FIELD_NUMBER: _ClassVar[int]
    FONTSM_STA_FIELD_NUMBER: _ClassVar[int]
    DFONTSM_STA_FIELD_NUMBER: _ClassVar[int]
    kind: ControllerKind
    preset: str
    fontsm: FontsmGainSet
    fontsm_sta: FontsmStaGainSet
    dfontsm_sta: DfontsmStaGainSet
    def __init__(self, kind: _Optional[_Union[ControllerKind, str]] = ..., preset: _Optional[str] = ..., fontsm: _Optional[_Union[FontsmGainSet, _Mapping]] = ..., fontsm_sta: _Optional[_Union[FontsmStaGainSet, _Mapping]] = ..., dfontsm_sta: _Optional[_Union[DfontsmStaGainSet, _Mapping]] = ...) -> None: ...

class FontsmGains(_message.Message):
    __slots__ = ("k", "alpha", "k1", "k2", "b")
    K_FIELD_NUMBER: _ClassVar[int]
    ALPHA_FIELD_NUMBER: _ClassVar[int]
    LAMBDA_FIELD_NUMBER: _ClassVar[int]
    K1_FIELD_NUMBER: _ClassVar[int]
    K2_FIELD_NUMBER: _ClassVar[int]
    B_FIELD_NUMBER: _ClassVar[int]
    k: float
    alpha: float
    k1: float
    k2: float
    b: float
    def __init__(self, k: _Optional[float] = ..., alpha: _Optional[float] = ..., k1: _Optional[float] = ..., k2: _Optional[float] = ..., b: _Optional[float] = ..., **kwargs) -> None: ...

class FontsmGainSet(_message.Message):
    __slots__ = ("joints",)
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    joints: _containers.RepeatedCompositeFieldContainer[FontsmGains]
    def __init__(self, joints: _Optional[_Iterable[_Union[FontsmGains, _Mapping]]] = ...) -> None: ...

class FontsmStaGains(_message.Message):
    __slots__ = ("k", "alpha", "rho1", "rho3")
    K_FIELD_NUMBER: _ClassVar[int]
    ALPHA_FIELD_NUMBER: _ClassVar[int]
    LAMBDA_FIELD_NUMBER: _ClassVar[int]
    RHO1_FIELD_NUMBER: _ClassVar[int]
    RHO3_FIELD_NUMBER: _ClassVar[int]
    k: float
    alpha: float
    rho1: float
    rho3: float
    def __init__(self, k: _Optional[float] = ..., alpha: _Optional[float] = ..., rho1: _Optional[float] = ..., rho3: _Optional[float] = ..., **kwargs) -> None: ...

class FontsmStaGainSet(_message.Message):
    __slots__ = ("joints",)
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    joints: _containers.RepeatedCompositeFieldContainer[FontsmStaGains]
    def __init__(self, joints: _Optional[_Iterable[_Union[FontsmStaGains, _Mapping]]] = ...) -> None: ...

class DfontsmStaGains(_message.Message):
    __slots__ = ("k0", "delta0", "rho0", "alpha_kappa", "alpha", "rho1", "rho3")
    K0_FIELD_NUMBER: _ClassVar[int]
    DELTA0_FIELD_NUMBER: _ClassVar[int]
    RHO0_FIELD_NUMBER: _ClassVar[int]
    ALPHA_KAPPA_FIELD_NUMBER: _ClassVar[int]
    ALPHA_FIELD_NUMBER: _ClassVar[int]
    LAMBDA_FIELD_NUMBER: _ClassVar[int]
    RHO1_FIELD_NUMBER: _ClassVar[int]
    RHO3_FIELD_NUMBER: _ClassVar[int]
    k0: float
    delta0: float
    rho0: float
    alpha_kappa: float
    alpha: float
    rho1: float
    rho3: float
    def __init__(self, k0: _Optional[float] = ..., delta0: _Optional[float] = ..., rho0: _Optional[float] = ..., alpha_kappa: _Optional[float] = ..., alpha: _Optional[float] = ..., rho1: _Optional[float] = ..., rho3: _Optional[float] = ..., **kwargs) -> None: ...

class DfontsmStaGainSet(_message.Message):
    __slots__ = ("joints",)
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    joints: _containers.RepeatedCompositeFieldContainer[DfontsmStaGains]
    def __init__(self, joints: _Optional[_Iterable[_Union[DfontsmStaGains, _Mapping]]] = ...) -> None: ...

class Session(_message.Message):
    __slots__ = ("id", "model_name", "dof", "controller_kind", "control_period_s", "state", "samples", "last_t_s")
    ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_NAME_FIELD_NUMBER: _ClassVar[int]
    DOF_FIELD_NUMBER: _ClassVar[int]
    CONTROLLER_KIND_FIELD_NUMBER: _ClassVar[int]
    CONTROL_PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    LAST_T_S_FIELD_NUMBER: _ClassVar[int]
    id: str
    model_name: str
    dof: int
    controller_kind: ControllerKind
    control_period_s: float
    state: SessionState
    samples: int
    last_t_s: float
    def __init__(self, id: _Optional[str] = ..., model_name: _Optional[str] = ..., dof: _Optional[int] = ..., controller_kind: _Optional[_Union[ControllerKind, str]] = ..., control_period_s: _Optional[float] = ..., state: _Optional[_Union[SessionState, str]] = ..., samples: _Optional[int] = ..., last_t_s: _Optional[float] = ...) -> None: ...

class GetSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class ListSessionsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListSessionsResponse(_message.Message):
    __slots__ = ("sessions",)
    SESSIONS_FIELD_NUMBER: _ClassVar[int]
    sessions: _containers.RepeatedCompositeFieldContainer[Session]
    def __init__(self, sessions: _Optional[_Iterable[_Union[Session, _Mapping]]] = ...) -> None: ...

class CloseSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class CloseSessionResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Trajectory(_message.Message):
    __slots__ = ("sinusoid", "waypoints", "minimum_jerk")
    SINUSOID_FIELD_NUMBER: _ClassVar[int]
    WAYPOINTS_FIELD_NUMBER: _ClassVar[int]
    MINIMUM_JERK_FIELD_NUMBER: _ClassVar[int]
    sinusoid: Sinusoid
    waypoints: Waypoints
    minimum_jerk: MinimumJerk
    def __init__(self, sinusoid: _Optional[_Union[Sinusoid, _Mapping]] = ..., waypoints: _Optional[_Union[Waypoints, _Mapping]] = ..., minimum_jerk: _Optional[_Union[MinimumJerk, _Mapping]] = ...) -> None: ...

class Sinusoid(_message.Message):
    __slots__ = ("joints",)
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    joints: _containers.RepeatedCompositeFieldContainer[SineJoint]
    def __init__(self, joints: _Optional[_Iterable[_Union[SineJoint, _Mapping]]] = ...) -> None: ...

class SineJoint(_message.Message):
    __slots__ = ("amplitude_rad", "frequency_hz", "phase_rad", "offset_rad")
    AMPLITUDE_RAD_FIELD_NUMBER: _ClassVar[int]
    FREQUENCY_HZ_FIELD_NUMBER: _ClassVar[int]
    PHASE_RAD_FIELD_NUMBER: _ClassVar[int]
    OFFSET_RAD_FIELD_NUMBER: _ClassVar[int]
    amplitude_rad: float
    frequency_hz: float
    phase_rad: float
    offset_rad: float
    def __init__(self, amplitude_rad: _Optional[float] = ..., frequency_hz: _Optional[float] = ..., phase_rad: _Optional[float] = ..., offset_rad: _Optional[float] = ...) -> None: ...

class Waypoints(_message.Message):
    __slots__ = ("points",)
    POINTS_FIELD_NUMBER: _ClassVar[int]
    points: _containers.RepeatedCompositeFieldContainer[Waypoint]
    def __init__(self, points: _Optional[_Iterable[_Union[Waypoint, _Mapping]]] = ...) -> None: ...

class Waypoint(_message.Message):
    __slots__ = ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2")
    T_S_FIELD_NUMBER: _ClassVar[int]
    Q_RAD_FIELD_NUMBER: _ClassVar[int]
    QD_RAD_S_FIELD_NUMBER: _ClassVar[int]
    QDD_RAD_S2_FIELD_NUMBER: _ClassVar[int]
    t_s: float
    q_rad: _containers.RepeatedScalarFieldContainer[float]
    qd_rad_s: _containers.RepeatedScalarFieldContainer[float]
    qdd_rad_s2: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, t_s: _Optional[float] = ..., q_rad: _Optional[_Iterable[float]] = ..., qd_rad_s: _Optional[_Iterable[float]] = ..., qdd_rad_s2: _Optional[_Iterable[float]] = ...) -> None: ...

class MinimumJerk(_message.Message):
    __slots__ = ("from_rad", "to_rad", "start_s", "duration_s")
    FROM_RAD_FIELD_NUMBER: _ClassVar[int]
    TO_RAD_FIELD_NUMBER: _ClassVar[int]
    START_S_FIELD_NUMBER: _ClassVar[int]
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    from_rad: _containers.RepeatedScalarFieldContainer[float]
    to_rad: _containers.RepeatedScalarFieldContainer[float]
    start_s: float
    duration_s: float
    def __init__(self, from_rad: _Optional[_Iterable[float]] = ..., to_rad: _Optional[_Iterable[float]] = ..., start_s: _Optional[float] = ..., duration_s: _Optional[float] = ...) -> None: ...

class TrajectoryUpdate(_message.Message):
    __slots__ = ("trajectory", "mode", "splice_at_s", "blend_s")
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    SPLICE_AT_S_FIELD_NUMBER: _ClassVar[int]
    BLEND_S_FIELD_NUMBER: _ClassVar[int]
    trajectory: Trajectory
    mode: UpdateMode
    splice_at_s: float
    blend_s: float
    def __init__(self, trajectory: _Optional[_Union[Trajectory, _Mapping]] = ..., mode: _Optional[_Union[UpdateMode, str]] = ..., splice_at_s: _Optional[float] = ..., blend_s: _Optional[float] = ...) -> None: ...

class ControlRequest(_message.Message):
    __slots__ = ("attach", "trajectory", "state")
    ATTACH_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    attach: Attach
    trajectory: TrajectoryUpdate
    state: StateSample
    def __init__(self, attach: _Optional[_Union[Attach, _Mapping]] = ..., trajectory: _Optional[_Union[TrajectoryUpdate, _Mapping]] = ..., state: _Optional[_Union[StateSample, _Mapping]] = ...) -> None: ...

class Attach(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class StateSample(_message.Message):
    __slots__ = ("seq", "t_s", "q_rad", "qd_rad_s", "restart")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    T_S_FIELD_NUMBER: _ClassVar[int]
    Q_RAD_FIELD_NUMBER: _ClassVar[int]
    QD_RAD_S_FIELD_NUMBER: _ClassVar[int]
    RESTART_FIELD_NUMBER: _ClassVar[int]
    seq: int
    t_s: float
    q_rad: _containers.RepeatedScalarFieldContainer[float]
    qd_rad_s: _containers.RepeatedScalarFieldContainer[float]
    restart: bool
    def __init__(self, seq: _Optional[int] = ..., t_s: _Optional[float] = ..., q_rad: _Optional[_Iterable[float]] = ..., qd_rad_s: _Optional[_Iterable[float]] = ..., restart: _Optional[bool] = ...) -> None: ...

class ControlResponse(_message.Message):
    __slots__ = ("attached", "torque", "event")
    ATTACHED_FIELD_NUMBER: _ClassVar[int]
    TORQUE_FIELD_NUMBER: _ClassVar[int]
    EVENT_FIELD_NUMBER: _ClassVar[int]
    attached: Attached
    torque: TorqueCommand
    event: Event
    def __init__(self, attached: _Optional[_Union[Attached, _Mapping]] = ..., torque: _Optional[_Union[TorqueCommand, _Mapping]] = ..., event: _Optional[_Union[Event, _Mapping]] = ...) -> None: ...

class Attached(_message.Message):
    __slots__ = ("session",)
    SESSION_FIELD_NUMBER: _ClassVar[int]
    session: Session
    def __init__(self, session: _Optional[_Union[Session, _Mapping]] = ...) -> None: ...

class TorqueCommand(_message.Message):
    __slots__ = ("seq", "t_s", "tau_nm", "deadline_s", "diagnostics", "missed_periods")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    T_S_FIELD_NUMBER: _ClassVar[int]
    TAU_NM_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_S_FIELD_NUMBER: _ClassVar[int]
    DIAGNOSTICS_FIELD_NUMBER: _ClassVar[int]
    MISSED_PERIODS_FIELD_NUMBER: _ClassVar[int]
    seq: int
    t_s: float
    tau_nm: _containers.RepeatedScalarFieldContainer[float]
    deadline_s: float
    diagnostics: Diagnostics
    missed_periods: int
    def __init__(self, seq: _Optional[int] = ..., t_s: _Optional[float] = ..., tau_nm: _Optional[_Iterable[float]] = ..., deadline_s: _Optional[float] = ..., diagnostics: _Optional[_Union[Diagnostics, _Mapping]] = ..., missed_periods: _Optional[int] = ...) -> None: ...

class Diagnostics(_message.Message):
    __slots__ = ("e_rad", "s", "k_star", "clipped")
    E_RAD_FIELD_NUMBER: _ClassVar[int]
    S_FIELD_NUMBER: _ClassVar[int]
    K_STAR_FIELD_NUMBER: _ClassVar[int]
    CLIPPED_FIELD_NUMBER: _ClassVar[int]
    e_rad: _containers.RepeatedScalarFieldContainer[float]
    s: _containers.RepeatedScalarFieldContainer[float]
    k_star: _containers.RepeatedScalarFieldContainer[float]
    clipped: _containers.RepeatedScalarFieldContainer[bool]
    def __init__(self, e_rad: _Optional[_Iterable[float]] = ..., s: _Optional[_Iterable[float]] = ..., k_star: _Optional[_Iterable[float]] = ..., clipped: _Optional[_Iterable[bool]] = ...) -> None: ...

class Event(_message.Message):
    __slots__ = ("kind", "message", "field", "seq")
    KIND_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    FIELD_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    kind: EventKind
    message: str
    field: str
    seq: int
    def __init__(self, kind: _Optional[_Union[EventKind, str]] = ..., message: _Optional[str] = ..., field: _Optional[str] = ..., seq: _Optional[int] = ...) -> None: ...

class FrameOpen(_message.Message):
    __slots__ = ("token", "session_id", "session_ids")
    TOKEN_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_IDS_FIELD_NUMBER: _ClassVar[int]
    token: str
    session_id: str
    session_ids: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, token: _Optional[str] = ..., session_id: _Optional[str] = ..., session_ids: _Optional[_Iterable[str]] = ...) -> None: ...

class FrameStatus(_message.Message):
    __slots__ = ("code", "message", "field")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    FIELD_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    field: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ..., field: _Optional[str] = ...) -> None: ...

class BatchRequest(_message.Message):
    __slots__ = ("attach", "samples", "trajectory")
    ATTACH_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    attach: BatchAttach
    samples: SampleBatch
    trajectory: BatchTrajectoryUpdate
    def __init__(self, attach: _Optional[_Union[BatchAttach, _Mapping]] = ..., samples: _Optional[_Union[SampleBatch, _Mapping]] = ..., trajectory: _Optional[_Union[BatchTrajectoryUpdate, _Mapping]] = ...) -> None: ...

class BatchAttach(_message.Message):
    __slots__ = ("session_ids",)
    SESSION_IDS_FIELD_NUMBER: _ClassVar[int]
    session_ids: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, session_ids: _Optional[_Iterable[str]] = ...) -> None: ...

class SampleBatch(_message.Message):
    __slots__ = ("samples",)
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    samples: _containers.RepeatedCompositeFieldContainer[BatchSample]
    def __init__(self, samples: _Optional[_Iterable[_Union[BatchSample, _Mapping]]] = ...) -> None: ...

class BatchSample(_message.Message):
    __slots__ = ("session", "state")
    SESSION_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    session: int
    state: StateSample
    def __init__(self, session: _Optional[int] = ..., state: _Optional[_Union[StateSample, _Mapping]] = ...) -> None: ...

class BatchTrajectoryUpdate(_message.Message):
    __slots__ = ("session", "update")
    SESSION_FIELD_NUMBER: _ClassVar[int]
    UPDATE_FIELD_NUMBER: _ClassVar[int]
    session: int
    update: TrajectoryUpdate
    def __init__(self, session: _Optional[int] = ..., update: _Optional[_Union[TrajectoryUpdate, _Mapping]] = ...) -> None: ...

class BatchResponse(_message.Message):
    __slots__ = ("attached", "replies")
    ATTACHED_FIELD_NUMBER: _ClassVar[int]
    REPLIES_FIELD_NUMBER: _ClassVar[int]
    attached: BatchAttached
    replies: ReplyBatch
    def __init__(self, attached: _Optional[_Union[BatchAttached, _Mapping]] = ..., replies: _Optional[_Union[ReplyBatch, _Mapping]] = ...) -> None: ...

class BatchAttached(_message.Message):
    __slots__ = ("sessions",)
    SESSIONS_FIELD_NUMBER: _ClassVar[int]
    sessions: _containers.RepeatedCompositeFieldContainer[Session]
    def __init__(self, sessions: _Optional[_Iterable[_Union[Session, _Mapping]]] = ...) -> None: ...

class ReplyBatch(_message.Message):
    __slots__ = ("replies",)
    REPLIES_FIELD_NUMBER: _ClassVar[int]
    replies: _containers.RepeatedCompositeFieldContainer[BatchReply]
    def __init__(self, replies: _Optional[_Iterable[_Union[BatchReply, _Mapping]]] = ...) -> None: ...

class BatchReply(_message.Message):
    __slots__ = ("session", "torque", "event")
    SESSION_FIELD_NUMBER: _ClassVar[int]
    TORQUE_FIELD_NUMBER: _ClassVar[int]
    EVENT_FIELD_NUMBER: _ClassVar[int]
    session: int
    torque: TorqueCommand
    event: Event
    def __init__(self, session: _Optional[int] = ..., torque: _Optional[_Union[TorqueCommand, _Mapping]] = ..., event: _Optional[_Union[Event, _Mapping]] = ...) -> None: ...

class EchoRequest(_message.Message):
    __slots__ = ("payload",)
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    payload: bytes
    def __init__(self, payload: _Optional[bytes] = ...) -> None: ...

class EchoResponse(_message.Message):
    __slots__ = ("payload",)
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    payload: bytes
    def __init__(self, payload: _Optional[bytes] = ...) -> None: ...
