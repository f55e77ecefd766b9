from torqued.v1 import control_pb2 as _control_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SensorKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SENSOR_KIND_UNSPECIFIED: _ClassVar[SensorKind]
    SENSOR_KIND_IDEAL: _ClassVar[SensorKind]
    SENSOR_KIND_HALL: _ClassVar[SensorKind]

class ExperimentState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    EXPERIMENT_STATE_UNSPECIFIED: _ClassVar[ExperimentState]
    EXPERIMENT_STATE_QUEUED: _ClassVar[ExperimentState]
    EXPERIMENT_STATE_RUNNING: _ClassVar[ExperimentState]
    EXPERIMENT_STATE_SUCCEEDED: _ClassVar[ExperimentState]
    EXPERIMENT_STATE_FAILED: _ClassVar[ExperimentState]
    EXPERIMENT_STATE_CANCELLED: _ClassVar[ExperimentState]
SENSOR_KIND_UNSPECIFIED: SensorKind
SENSOR_KIND_IDEAL: SensorKind
SENSOR_KIND_HALL: SensorKind
EXPERIMENT_STATE_UNSPECIFIED: ExperimentState
EXPERIMENT_STATE_QUEUED: ExperimentState
EXPERIMENT_STATE_RUNNING: ExperimentState
EXPERIMENT_STATE_SUCCEEDED: ExperimentState
EXPERIMENT_STATE_FAILED: ExperimentState
EXPERIMENT_STATE_CANCELLED: ExperimentState

class ExperimentSpec(_message.Message):
    __slots__ = ("name", "target", "model", "controllers", "case", "duration_s", "sim", "repetitions", "priority", "not_before_unix_ms", "control_period_s", "tune")
    NAME_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    CONTROLLERS_FIELD_NUMBER: _ClassVar[int]
    CASE_FIELD_NUMBER: _ClassVar[int]
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    SIM_FIELD_NUMBER: _ClassVar[int]
    REPETITIONS_FIELD_NUMBER: _ClassVar[int]
    PRIORITY_FIELD_NUMBER: _ClassVar[int]
    NOT_BEFORE_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    CONTROL_PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    TUNE_FIELD_NUMBER: _ClassVar[int]
    name: str
    target: str
    model: _control_pb2.ArmModelSpec
    controllers: _containers.RepeatedCompositeFieldContainer[_control_pb2.ControllerSpec]
    case: CaseSpec
    duration_s: float
    sim: SimSpec
    repetitions: int
    priority: int
    not_before_unix_ms: int
    control_period_s: float
    tune: TuneSpec
    def __init__(self, name: _Optional[str] = ..., target: _Optional[str] = ..., model: _Optional[_Union[_control_pb2.ArmModelSpec, _Mapping]] = ..., controllers: _Optional[_Iterable[_Union[_control_pb2.ControllerSpec, _Mapping]]] = ..., case: _Optional[_Union[CaseSpec, _Mapping]] = ..., duration_s: _Optional[float] = ..., sim: _Optional[_Union[SimSpec, _Mapping]] = ..., repetitions: _Optional[int] = ..., priority: _Optional[int] = ..., not_before_unix_ms: _Optional[int] = ..., control_period_s: _Optional[float] = ..., tune: _Optional[_Union[TuneSpec, _Mapping]] = ...) -> None: ...

class TuneSpec(_message.Message):
    __slots__ = ("budget", "seed", "chattering_weight_mm_per_nm", "sigma0")
    BUDGET_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    CHATTERING_WEIGHT_MM_PER_NM_FIELD_NUMBER: _ClassVar[int]
    SIGMA0_FIELD_NUMBER: _ClassVar[int]
    budget: int
    seed: int
    chattering_weight_mm_per_nm: float
    sigma0: float
    def __init__(self, budget: _Optional[int] = ..., seed: _Optional[int] = ..., chattering_weight_mm_per_nm: _Optional[float] = ..., sigma0: _Optional[float] = ...) -> None: ...

class CaseSpec(_message.Message):
    __slots__ = ("preset", "custom")
    PRESET_FIELD_NUMBER: _ClassVar[int]
    CUSTOM_FIELD_NUMBER: _ClassVar[int]
    preset: str
    custom: CustomCase
    def __init__(self, preset: _Optional[str] = ..., custom: _Optional[_Union[CustomCase, _Mapping]] = ...) -> None: ...

class CustomCase(_message.Message):
    __slots__ = ("trajectory", "initial_q_rad", "duration_s")
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    INITIAL_Q_RAD_FIELD_NUMBER: _ClassVar[int]
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    trajectory: _control_pb2.Trajectory
    initial_q_rad: _containers.RepeatedScalarFieldContainer[float]
    duration_s: float
    def __init__(self, trajectory: _Optional[_Union[_control_pb2.Trajectory, _Mapping]] = ..., initial_q_rad: _Optional[_Iterable[float]] = ..., duration_s: _Optional[float] = ...) -> None: ...

class SimSpec(_message.Message):
    __slots__ = ("sensor", "mismatch", "disturbance")
    SENSOR_FIELD_NUMBER: _ClassVar[int]
    MISMATCH_FIELD_NUMBER: _ClassVar[int]
    DISTURBANCE_FIELD_NUMBER: _ClassVar[int]
    sensor: SensorKind
    mismatch: ModelMismatch
    disturbance: Disturbance
    def __init__(self, sensor: _Optional[_Union[SensorKind, str]] = ..., mismatch: _Optional[_Union[ModelMismatch, _Mapping]] = ..., disturbance: _Optional[_Union[Disturbance, _Mapping]] = ...) -> None: ...

class ModelMismatch(_message.Message):
    __slots__ = ("mass", "inertia", "friction")
    MASS_FIELD_NUMBER: _ClassVar[int]
    INERTIA_FIELD_NUMBER: _ClassVar[int]
    FRICTION_FIELD_NUMBER: _ClassVar[int]
    mass: float
    inertia: float
    friction: float
    def __init__(self, mass: _Optional[float] = ..., inertia: _Optional[float] = ..., friction: _Optional[float] = ...) -> None: ...

class Disturbance(_message.Message):
    __slots__ = ("step", "sine")
    STEP_FIELD_NUMBER: _ClassVar[int]
    SINE_FIELD_NUMBER: _ClassVar[int]
    step: StepDisturbance
    sine: SineDisturbance
    def __init__(self, step: _Optional[_Union[StepDisturbance, _Mapping]] = ..., sine: _Optional[_Union[SineDisturbance, _Mapping]] = ...) -> None: ...

class StepDisturbance(_message.Message):
    __slots__ = ("start_s", "torque_nm")
    START_S_FIELD_NUMBER: _ClassVar[int]
    TORQUE_NM_FIELD_NUMBER: _ClassVar[int]
    start_s: float
    torque_nm: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, start_s: _Optional[float] = ..., torque_nm: _Optional[_Iterable[float]] = ...) -> None: ...

class SineDisturbance(_message.Message):
    __slots__ = ("amplitude_nm", "frequency_hz")
    AMPLITUDE_NM_FIELD_NUMBER: _ClassVar[int]
    FREQUENCY_HZ_FIELD_NUMBER: _ClassVar[int]
    amplitude_nm: _containers.RepeatedScalarFieldContainer[float]
    frequency_hz: float
    def __init__(self, amplitude_nm: _Optional[_Iterable[float]] = ..., frequency_hz: _Optional[float] = ...) -> None: ...

class Experiment(_message.Message):
    __slots__ = ("id", "owner", "spec", "state", "reason", "progress_percent", "runs_done", "runs_total", "submitted_unix_ms", "started_unix_ms", "finished_unix_ms", "attempts")
    ID_FIELD_NUMBER: _ClassVar[int]
    OWNER_FIELD_NUMBER: _ClassVar[int]
    SPEC_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_PERCENT_FIELD_NUMBER: _ClassVar[int]
    RUNS_DONE_FIELD_NUMBER: _ClassVar[int]
    RUNS_TOTAL_FIELD_NUMBER: _ClassVar[int]
    SUBMITTED_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    STARTED_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    FINISHED_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    ATTEMPTS_FIELD_NUMBER: _ClassVar[int]
    id: str
    owner: str
    spec: ExperimentSpec
    state: ExperimentState
    reason: str
    progress_percent: float
    runs_done: int
    runs_total: int
    submitted_unix_ms: int
    started_unix_ms: int
    finished_unix_ms: int
    attempts: int
    def __init__(self, id: _Optional[str] = ..., owner: _Optional[str] = ..., spec: _Optional[_Union[ExperimentSpec, _Mapping]] = ..., state: _Optional[_Union[ExperimentState, str]] = ..., reason: _Optional[str] = ..., progress_percent: _Optional[float] = ..., runs_done: _Optional[int] = ..., runs_total: _Optional[int] = ..., submitted_unix_ms: _Optional[int] = ..., started_unix_ms: _Optional[int] = ..., finished_unix_ms: _Optional[int] = ..., attempts: _Optional[int] = ...) -> None: ...

class SubmitExperimentRequest(_message.Message):
    __slots__ = ("spec",)
    SPEC_FIELD_NUMBER: _ClassVar[int]
    spec: ExperimentSpec
    def __init__(self, spec: _Optional[_Union[ExperimentSpec, _Mapping]] = ...) -> None: ...

class GetExperimentRequest(_message.Message):
    __slots__ = ("experiment_id",)
    EXPERIMENT_ID_FIELD_NUMBER: _ClassVar[int]
    experiment_id: str
    def __init__(self, experiment_id: _Optional[str] = ...) -> None: ...

class CancelExperimentRequest(_message.Message):
    __slots__ = ("experiment_id",)
    EXPERIMENT_ID_FIELD_NUMBER: _ClassVar[int]
    experiment_id: str
    def __init__(self, experiment_id: _Optional[str] = ...) -> None: ...

class WatchExperimentRequest(_message.Message):
    __slots__ = ("experiment_id",)
    EXPERIMENT_ID_FIELD_NUMBER: _ClassVar[int]
    experiment_id: str
    def __init__(self, experiment_id: _Optional[str] = ...) -> None: ...

class ListExperimentsRequest(_message.Message):
    __slots__ = ("state", "target", "owner", "page_size", "page_token")
    STATE_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    OWNER_FIELD_NUMBER: _ClassVar[int]
    PAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    state: ExperimentState
    target: str
    owner: str
    page_size: int
    page_token: str
    def __init__(self, state: _Optional[_Union[ExperimentState, str]] = ..., target: _Optional[str] = ..., owner: _Optional[str] = ..., page_size: _Optional[int] = ..., page_token: _Optional[str] = ...) -> None: ...

class ListExperimentsResponse(_message.Message):
    __slots__ = ("experiments", "next_page_token")
    EXPERIMENTS_FIELD_NUMBER: _ClassVar[int]
    NEXT_PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    experiments: _containers.RepeatedCompositeFieldContainer[Experiment]
    next_page_token: str
    def __init__(self, experiments: _Optional[_Iterable[_Union[Experiment, _Mapping]]] = ..., next_page_token: _Optional[str] = ...) -> None: ...

class ResultsRequest(_message.Message):
    __slots__ = ("experiment_id",)
    EXPERIMENT_ID_FIELD_NUMBER: _ClassVar[int]
    experiment_id: str
    def __init__(self, experiment_id: _Optional[str] = ...) -> None: ...

class ExperimentResults(_message.Message):
    __slots__ = ("experiment", "runs", "tables", "tuned", "server_version")
    EXPERIMENT_FIELD_NUMBER: _ClassVar[int]
    RUNS_FIELD_NUMBER: _ClassVar[int]
    TABLES_FIELD_NUMBER: _ClassVar[int]
    TUNED_FIELD_NUMBER: _ClassVar[int]
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    experiment: Experiment
    runs: _containers.RepeatedCompositeFieldContainer[RunResult]
    tables: _containers.RepeatedCompositeFieldContainer[Table]
    tuned: TunedGains
    server_version: str
    def __init__(self, experiment: _Optional[_Union[Experiment, _Mapping]] = ..., runs: _Optional[_Iterable[_Union[RunResult, _Mapping]]] = ..., tables: _Optional[_Iterable[_Union[Table, _Mapping]]] = ..., tuned: _Optional[_Union[TunedGains, _Mapping]] = ..., server_version: _Optional[str] = ...) -> None: ...

class TunedGains(_message.Message):
    __slots__ = ("controller", "objective", "run_index")
    CONTROLLER_FIELD_NUMBER: _ClassVar[int]
    OBJECTIVE_FIELD_NUMBER: _ClassVar[int]
    RUN_INDEX_FIELD_NUMBER: _ClassVar[int]
    controller: _control_pb2.ControllerSpec
    objective: float
    run_index: int
    def __init__(self, controller: _Optional[_Union[_control_pb2.ControllerSpec, _Mapping]] = ..., objective: _Optional[float] = ..., run_index: _Optional[int] = ...) -> None: ...

class RunResult(_message.Message):
    __slots__ = ("index", "controller", "kind", "repetition", "metrics", "warnings", "objective", "candidate", "failure")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    CONTROLLER_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    REPETITION_FIELD_NUMBER: _ClassVar[int]
    METRICS_FIELD_NUMBER: _ClassVar[int]
    WARNINGS_FIELD_NUMBER: _ClassVar[int]
    OBJECTIVE_FIELD_NUMBER: _ClassVar[int]
    CANDIDATE_FIELD_NUMBER: _ClassVar[int]
    FAILURE_FIELD_NUMBER: _ClassVar[int]
    index: int
    controller: int
    kind: _control_pb2.ControllerKind
    repetition: int
    metrics: RunMetrics
    warnings: _containers.RepeatedScalarFieldContainer[str]
    objective: float
    candidate: _containers.RepeatedScalarFieldContainer[float]
    failure: str
    def __init__(self, index: _Optional[int] = ..., controller: _Optional[int] = ..., kind: _Optional[_Union[_control_pb2.ControllerKind, str]] = ..., repetition: _Optional[int] = ..., metrics: _Optional[_Union[RunMetrics, _Mapping]] = ..., warnings: _Optional[_Iterable[str]] = ..., objective: _Optional[float] = ..., candidate: _Optional[_Iterable[float]] = ..., failure: _Optional[str] = ...) -> None: ...

class RunMetrics(_message.Message):
    __slots__ = ("convergence_s", "chattering_nm", "chattering_after_1s_nm", "joint_rmse_deg", "terminal_rmse_mm", "max_abs_torque_nm", "torque_squared_integral_nm2_s")
    CONVERGENCE_S_FIELD_NUMBER: _ClassVar[int]
    CHATTERING_NM_FIELD_NUMBER: _ClassVar[int]
    CHATTERING_AFTER_1S_NM_FIELD_NUMBER: _ClassVar[int]
    JOINT_RMSE_DEG_FIELD_NUMBER: _ClassVar[int]
    TERMINAL_RMSE_MM_FIELD_NUMBER: _ClassVar[int]
    MAX_ABS_TORQUE_NM_FIELD_NUMBER: _ClassVar[int]
    TORQUE_SQUARED_INTEGRAL_NM2_S_FIELD_NUMBER: _ClassVar[int]
    convergence_s: _containers.RepeatedScalarFieldContainer[float]
    chattering_nm: _containers.RepeatedScalarFieldContainer[float]
    chattering_after_1s_nm: _containers.RepeatedScalarFieldContainer[float]
    joint_rmse_deg: _containers.RepeatedScalarFieldContainer[float]
    terminal_rmse_mm: _containers.RepeatedScalarFieldContainer[float]
    max_abs_torque_nm: _containers.RepeatedScalarFieldContainer[float]
    torque_squared_integral_nm2_s: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, convergence_s: _Optional[_Iterable[float]] = ..., chattering_nm: _Optional[_Iterable[float]] = ..., chattering_after_1s_nm: _Optional[_Iterable[float]] = ..., joint_rmse_deg: _Optional[_Iterable[float]] = ..., terminal_rmse_mm: _Optional[_Iterable[float]] = ..., max_abs_torque_nm: _Optional[_Iterable[float]] = ..., torque_squared_integral_nm2_s: _Optional[_Iterable[float]] = ...) -> None: ...

class Table(_message.Message):
    __slots__ = ("title", "columns", "rows")
    TITLE_FIELD_NUMBER: _ClassVar[int]
    COLUMNS_FIELD_NUMBER: _ClassVar[int]
    ROWS_FIELD_NUMBER: _ClassVar[int]
    title: str
    columns: _containers.RepeatedScalarFieldContainer[str]
    rows: _containers.RepeatedCompositeFieldContainer[TableRow]
    def __init__(self, title: _Optional[str] = ..., columns: _Optional[_Iterable[str]] = ..., rows: _Optional[_Iterable[_Union[TableRow, _Mapping]]] = ...) -> None: ...

class TableRow(_message.Message):
    __slots__ = ("name", "cells")
    NAME_FIELD_NUMBER: _ClassVar[int]
    CELLS_FIELD_NUMBER: _ClassVar[int]
    name: str
    cells: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, name: _Optional[str] = ..., cells: _Optional[_Iterable[str]] = ...) -> None: ...

class SeriesRequest(_message.Message):
    __slots__ = ("experiment_id", "run_index")
    EXPERIMENT_ID_FIELD_NUMBER: _ClassVar[int]
    RUN_INDEX_FIELD_NUMBER: _ClassVar[int]
    experiment_id: str
    run_index: int
    def __init__(self, experiment_id: _Optional[str] = ..., run_index: _Optional[int] = ...) -> None: ...

class SeriesChunk(_message.Message):
    __slots__ = ("data",)
    DATA_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    def __init__(self, data: _Optional[bytes] = ...) -> None: ...
