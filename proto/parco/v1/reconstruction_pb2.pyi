from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class MeshFormat(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MESH_FORMAT_UNSPECIFIED: _ClassVar[MeshFormat]
    MESH_FORMAT_GLB: _ClassVar[MeshFormat]
    MESH_FORMAT_PLY: _ClassVar[MeshFormat]
    MESH_FORMAT_OBJ: _ClassVar[MeshFormat]

class MeshMethod(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MESH_METHOD_UNSPECIFIED: _ClassVar[MeshMethod]
    MESH_METHOD_SPARSE: _ClassVar[MeshMethod]
    MESH_METHOD_DENSE: _ClassVar[MeshMethod]

class Refinement(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    REFINEMENT_UNSPECIFIED: _ClassVar[Refinement]
    REFINEMENT_OFF: _ClassVar[Refinement]
    REFINEMENT_APPLIED: _ClassVar[Refinement]
    REFINEMENT_REVERTED: _ClassVar[Refinement]
    REFINEMENT_SHORTENED: _ClassVar[Refinement]
MESH_FORMAT_UNSPECIFIED: MeshFormat
MESH_FORMAT_GLB: MeshFormat
MESH_FORMAT_PLY: MeshFormat
MESH_FORMAT_OBJ: MeshFormat
MESH_METHOD_UNSPECIFIED: MeshMethod
MESH_METHOD_SPARSE: MeshMethod
MESH_METHOD_DENSE: MeshMethod
REFINEMENT_UNSPECIFIED: Refinement
REFINEMENT_OFF: Refinement
REFINEMENT_APPLIED: Refinement
REFINEMENT_REVERTED: Refinement
REFINEMENT_SHORTENED: Refinement

class PointCloud(_message.Message):
    __slots__ = ("data", "shape")
    DATA_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    shape: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, data: _Optional[bytes] = ..., shape: _Optional[_Iterable[int]] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("matrix",)
    MATRIX_FIELD_NUMBER: _ClassVar[int]
    matrix: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, matrix: _Optional[_Iterable[float]] = ...) -> None: ...

class CreateSessionRequest(_message.Message):
    __slots__ = ("window", "center", "sensor_pose", "idle_ttl_s")
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    CENTER_FIELD_NUMBER: _ClassVar[int]
    SENSOR_POSE_FIELD_NUMBER: _ClassVar[int]
    IDLE_TTL_S_FIELD_NUMBER: _ClassVar[int]
    window: int
    center: _containers.RepeatedScalarFieldContainer[float]
    sensor_pose: Pose
    idle_ttl_s: float
    def __init__(self, window: _Optional[int] = ..., center: _Optional[_Iterable[float]] = ..., sensor_pose: _Optional[_Union[Pose, _Mapping]] = ..., idle_ttl_s: _Optional[float] = ...) -> None: ...

class GetSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class DeleteSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class DeleteSessionResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListSessionsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class SessionSummary(_message.Message):
    __slots__ = ("id", "owner", "frames_seen", "created_at", "last_used_at", "expires_at")
    ID_FIELD_NUMBER: _ClassVar[int]
    OWNER_FIELD_NUMBER: _ClassVar[int]
    FRAMES_SEEN_FIELD_NUMBER: _ClassVar[int]
    CREATED_AT_FIELD_NUMBER: _ClassVar[int]
    LAST_USED_AT_FIELD_NUMBER: _ClassVar[int]
    EXPIRES_AT_FIELD_NUMBER: _ClassVar[int]
    id: str
    owner: str
    frames_seen: int
    created_at: str
    last_used_at: str
    expires_at: str
    def __init__(self, id: _Optional[str] = ..., owner: _Optional[str] = ..., frames_seen: _Optional[int] = ..., created_at: _Optional[str] = ..., last_used_at: _Optional[str] = ..., expires_at: _Optional[str] = ...) -> None: ...

class ListSessionsResponse(_message.Message):
    __slots__ = ("sessions", "max_sessions")
    SESSIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    sessions: _containers.RepeatedCompositeFieldContainer[SessionSummary]
    max_sessions: int
    def __init__(self, sessions: _Optional[_Iterable[_Union[SessionSummary, _Mapping]]] = ..., max_sessions: _Optional[int] = ...) -> None: ...

class SessionInfo(_message.Message):
    __slots__ = ("id", "window", "frames_held", "frames_seen", "last_frame_idx", "frame_indices", "center", "center_mode", "reanchors", "sensor_pose", "idle_ttl_s", "created_at", "last_used_at", "expires_at", "model_id")
    ID_FIELD_NUMBER: _ClassVar[int]
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    FRAMES_HELD_FIELD_NUMBER: _ClassVar[int]
    FRAMES_SEEN_FIELD_NUMBER: _ClassVar[int]
    LAST_FRAME_IDX_FIELD_NUMBER: _ClassVar[int]
    FRAME_INDICES_FIELD_NUMBER: _ClassVar[int]
    CENTER_FIELD_NUMBER: _ClassVar[int]
    CENTER_MODE_FIELD_NUMBER: _ClassVar[int]
    REANCHORS_FIELD_NUMBER: _ClassVar[int]
    SENSOR_POSE_FIELD_NUMBER: _ClassVar[int]
    IDLE_TTL_S_FIELD_NUMBER: _ClassVar[int]
    CREATED_AT_FIELD_NUMBER: _ClassVar[int]
    LAST_USED_AT_FIELD_NUMBER: _ClassVar[int]
    EXPIRES_AT_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    id: str
    window: int
    frames_held: int
    frames_seen: int
    last_frame_idx: int
    frame_indices: _containers.RepeatedScalarFieldContainer[int]
    center: _containers.RepeatedScalarFieldContainer[float]
    center_mode: str
    reanchors: int
    sensor_pose: Pose
    idle_ttl_s: float
    created_at: str
    last_used_at: str
    expires_at: str
    model_id: str
    def __init__(self, id: _Optional[str] = ..., window: _Optional[int] = ..., frames_held: _Optional[int] = ..., frames_seen: _Optional[int] = ..., last_frame_idx: _Optional[int] = ..., frame_indices: _Optional[_Iterable[int]] = ..., center: _Optional[_Iterable[float]] = ..., center_mode: _Optional[str] = ..., reanchors: _Optional[int] = ..., sensor_pose: _Optional[_Union[Pose, _Mapping]] = ..., idle_ttl_s: _Optional[float] = ..., created_at: _Optional[str] = ..., last_used_at: _Optional[str] = ..., expires_at: _Optional[str] = ..., model_id: _Optional[str] = ...) -> None: ...

class PushFrameRequest(_message.Message):
    __slots__ = ("session_id", "points", "frame_idx", "sensor_pose")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    FRAME_IDX_FIELD_NUMBER: _ClassVar[int]
    SENSOR_POSE_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    points: PointCloud
    frame_idx: int
    sensor_pose: Pose
    def __init__(self, session_id: _Optional[str] = ..., points: _Optional[_Union[PointCloud, _Mapping]] = ..., frame_idx: _Optional[int] = ..., sensor_pose: _Optional[_Union[Pose, _Mapping]] = ...) -> None: ...

class FrameAck(_message.Message):
    __slots__ = ("session_id", "frame_idx", "frames_held", "window", "frames_seen", "points_received", "points_inside", "replayed")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_IDX_FIELD_NUMBER: _ClassVar[int]
    FRAMES_HELD_FIELD_NUMBER: _ClassVar[int]
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    FRAMES_SEEN_FIELD_NUMBER: _ClassVar[int]
    POINTS_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    POINTS_INSIDE_FIELD_NUMBER: _ClassVar[int]
    REPLAYED_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    frame_idx: int
    frames_held: int
    window: int
    frames_seen: int
    points_received: int
    points_inside: int
    replayed: bool
    def __init__(self, session_id: _Optional[str] = ..., frame_idx: _Optional[int] = ..., frames_held: _Optional[int] = ..., window: _Optional[int] = ..., frames_seen: _Optional[int] = ..., points_received: _Optional[int] = ..., points_inside: _Optional[int] = ..., replayed: _Optional[bool] = ...) -> None: ...

class ObservationResidual(_message.Message):
    __slots__ = ("median_mm", "p90_mm", "fits", "feedforward_median_mm", "refinement", "view", "surface_variation", "blend", "views", "refine_frames", "scale", "companion")
    MEDIAN_MM_FIELD_NUMBER: _ClassVar[int]
    P90_MM_FIELD_NUMBER: _ClassVar[int]
    FITS_FIELD_NUMBER: _ClassVar[int]
    FEEDFORWARD_MEDIAN_MM_FIELD_NUMBER: _ClassVar[int]
    REFINEMENT_FIELD_NUMBER: _ClassVar[int]
    VIEW_FIELD_NUMBER: _ClassVar[int]
    SURFACE_VARIATION_FIELD_NUMBER: _ClassVar[int]
    BLEND_FIELD_NUMBER: _ClassVar[int]
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    REFINE_FRAMES_FIELD_NUMBER: _ClassVar[int]
    SCALE_FIELD_NUMBER: _ClassVar[int]
    COMPANION_FIELD_NUMBER: _ClassVar[int]
    median_mm: float
    p90_mm: float
    fits: bool
    feedforward_median_mm: float
    refinement: Refinement
    view: int
    surface_variation: float
    blend: int
    views: int
    refine_frames: int
    scale: float
    companion: str
    def __init__(self, median_mm: _Optional[float] = ..., p90_mm: _Optional[float] = ..., fits: _Optional[bool] = ..., feedforward_median_mm: _Optional[float] = ..., refinement: _Optional[_Union[Refinement, str]] = ..., view: _Optional[int] = ..., surface_variation: _Optional[float] = ..., blend: _Optional[int] = ..., views: _Optional[int] = ..., refine_frames: _Optional[int] = ..., scale: _Optional[float] = ..., companion: _Optional[str] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("stage", "ms")
    STAGE_FIELD_NUMBER: _ClassVar[int]
    MS_FIELD_NUMBER: _ClassVar[int]
    stage: str
    ms: float
    def __init__(self, stage: _Optional[str] = ..., ms: _Optional[float] = ...) -> None: ...

class GetMeshRequest(_message.Message):
    __slots__ = ("session_id", "format", "resolution", "method", "views", "blend")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    RESOLUTION_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    BLEND_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    format: MeshFormat
    resolution: int
    method: MeshMethod
    views: int
    blend: int
    def __init__(self, session_id: _Optional[str] = ..., format: _Optional[_Union[MeshFormat, str]] = ..., resolution: _Optional[int] = ..., method: _Optional[_Union[MeshMethod, str]] = ..., views: _Optional[int] = ..., blend: _Optional[int] = ...) -> None: ...

class Mesh(_message.Message):
    __slots__ = ("data", "format", "frame_idx", "empty", "genus", "components", "watertight", "vertices", "faces", "resolution", "method", "residual", "center", "timings")
    DATA_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    FRAME_IDX_FIELD_NUMBER: _ClassVar[int]
    EMPTY_FIELD_NUMBER: _ClassVar[int]
    GENUS_FIELD_NUMBER: _ClassVar[int]
    COMPONENTS_FIELD_NUMBER: _ClassVar[int]
    WATERTIGHT_FIELD_NUMBER: _ClassVar[int]
    VERTICES_FIELD_NUMBER: _ClassVar[int]
    FACES_FIELD_NUMBER: _ClassVar[int]
    RESOLUTION_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    CENTER_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    format: MeshFormat
    frame_idx: int
    empty: bool
    genus: int
    components: int
    watertight: bool
    vertices: int
    faces: int
    resolution: int
    method: MeshMethod
    residual: ObservationResidual
    center: _containers.RepeatedScalarFieldContainer[float]
    timings: _containers.RepeatedCompositeFieldContainer[Timing]
    def __init__(self, data: _Optional[bytes] = ..., format: _Optional[_Union[MeshFormat, str]] = ..., frame_idx: _Optional[int] = ..., empty: _Optional[bool] = ..., genus: _Optional[int] = ..., components: _Optional[int] = ..., watertight: _Optional[bool] = ..., vertices: _Optional[int] = ..., faces: _Optional[int] = ..., resolution: _Optional[int] = ..., method: _Optional[_Union[MeshMethod, str]] = ..., residual: _Optional[_Union[ObservationResidual, _Mapping]] = ..., center: _Optional[_Iterable[float]] = ..., timings: _Optional[_Iterable[_Union[Timing, _Mapping]]] = ...) -> None: ...

class GetSdfGridRequest(_message.Message):
    __slots__ = ("session_id", "resolution", "views", "blend")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    RESOLUTION_FIELD_NUMBER: _ClassVar[int]
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    BLEND_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    resolution: int
    views: int
    blend: int
    def __init__(self, session_id: _Optional[str] = ..., resolution: _Optional[int] = ..., views: _Optional[int] = ..., blend: _Optional[int] = ...) -> None: ...

class SdfGrid(_message.Message):
    __slots__ = ("session_id", "frame_idx", "resolution", "sdf", "origin", "voxel_size", "center", "residual")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_IDX_FIELD_NUMBER: _ClassVar[int]
    RESOLUTION_FIELD_NUMBER: _ClassVar[int]
    SDF_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_FIELD_NUMBER: _ClassVar[int]
    VOXEL_SIZE_FIELD_NUMBER: _ClassVar[int]
    CENTER_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    frame_idx: int
    resolution: int
    sdf: bytes
    origin: _containers.RepeatedScalarFieldContainer[float]
    voxel_size: float
    center: _containers.RepeatedScalarFieldContainer[float]
    residual: ObservationResidual
    def __init__(self, session_id: _Optional[str] = ..., frame_idx: _Optional[int] = ..., resolution: _Optional[int] = ..., sdf: _Optional[bytes] = ..., origin: _Optional[_Iterable[float]] = ..., voxel_size: _Optional[float] = ..., center: _Optional[_Iterable[float]] = ..., residual: _Optional[_Union[ObservationResidual, _Mapping]] = ...) -> None: ...

class QuerySdfRequest(_message.Message):
    __slots__ = ("session_id", "points", "views", "blend")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    BLEND_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    points: PointCloud
    views: int
    blend: int
    def __init__(self, session_id: _Optional[str] = ..., points: _Optional[_Union[PointCloud, _Mapping]] = ..., views: _Optional[int] = ..., blend: _Optional[int] = ...) -> None: ...

class SdfValues(_message.Message):
    __slots__ = ("session_id", "frame_idx", "sdf", "outside_domain", "center", "residual")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_IDX_FIELD_NUMBER: _ClassVar[int]
    SDF_FIELD_NUMBER: _ClassVar[int]
    OUTSIDE_DOMAIN_FIELD_NUMBER: _ClassVar[int]
    CENTER_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    frame_idx: int
    sdf: bytes
    outside_domain: int
    center: _containers.RepeatedScalarFieldContainer[float]
    residual: ObservationResidual
    def __init__(self, session_id: _Optional[str] = ..., frame_idx: _Optional[int] = ..., sdf: _Optional[bytes] = ..., outside_domain: _Optional[int] = ..., center: _Optional[_Iterable[float]] = ..., residual: _Optional[_Union[ObservationResidual, _Mapping]] = ...) -> None: ...

class ReconstructRequest(_message.Message):
    __slots__ = ("clouds", "format", "resolution", "center", "sensor_pose", "method", "views", "blend")
    CLOUDS_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    RESOLUTION_FIELD_NUMBER: _ClassVar[int]
    CENTER_FIELD_NUMBER: _ClassVar[int]
    SENSOR_POSE_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    BLEND_FIELD_NUMBER: _ClassVar[int]
    clouds: _containers.RepeatedCompositeFieldContainer[PointCloud]
    format: MeshFormat
    resolution: int
    center: _containers.RepeatedScalarFieldContainer[float]
    sensor_pose: Pose
    method: MeshMethod
    views: int
    blend: int
    def __init__(self, clouds: _Optional[_Iterable[_Union[PointCloud, _Mapping]]] = ..., format: _Optional[_Union[MeshFormat, str]] = ..., resolution: _Optional[int] = ..., center: _Optional[_Iterable[float]] = ..., sensor_pose: _Optional[_Union[Pose, _Mapping]] = ..., method: _Optional[_Union[MeshMethod, str]] = ..., views: _Optional[int] = ..., blend: _Optional[int] = ...) -> None: ...

class StreamFramesRequest(_message.Message):
    __slots__ = ("open", "frame", "mesh", "sdf_grid")
    OPEN_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    MESH_FIELD_NUMBER: _ClassVar[int]
    SDF_GRID_FIELD_NUMBER: _ClassVar[int]
    open: StreamOpen
    frame: PushFrameRequest
    mesh: GetMeshRequest
    sdf_grid: GetSdfGridRequest
    def __init__(self, open: _Optional[_Union[StreamOpen, _Mapping]] = ..., frame: _Optional[_Union[PushFrameRequest, _Mapping]] = ..., mesh: _Optional[_Union[GetMeshRequest, _Mapping]] = ..., sdf_grid: _Optional[_Union[GetSdfGridRequest, _Mapping]] = ...) -> None: ...

class StreamOpen(_message.Message):
    __slots__ = ("session_id", "mesh_every", "mesh")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    MESH_EVERY_FIELD_NUMBER: _ClassVar[int]
    MESH_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    mesh_every: int
    mesh: GetMeshRequest
    def __init__(self, session_id: _Optional[str] = ..., mesh_every: _Optional[int] = ..., mesh: _Optional[_Union[GetMeshRequest, _Mapping]] = ...) -> None: ...

class StreamFramesResponse(_message.Message):
    __slots__ = ("ack", "mesh", "sdf_grid", "error", "opened", "periodic_mesh")
    ACK_FIELD_NUMBER: _ClassVar[int]
    MESH_FIELD_NUMBER: _ClassVar[int]
    SDF_GRID_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    OPENED_FIELD_NUMBER: _ClassVar[int]
    PERIODIC_MESH_FIELD_NUMBER: _ClassVar[int]
    ack: FrameAck
    mesh: Mesh
    sdf_grid: SdfGrid
    error: StreamError
    opened: SessionInfo
    periodic_mesh: Mesh
    def __init__(self, ack: _Optional[_Union[FrameAck, _Mapping]] = ..., mesh: _Optional[_Union[Mesh, _Mapping]] = ..., sdf_grid: _Optional[_Union[SdfGrid, _Mapping]] = ..., error: _Optional[_Union[StreamError, _Mapping]] = ..., opened: _Optional[_Union[SessionInfo, _Mapping]] = ..., periodic_mesh: _Optional[_Union[Mesh, _Mapping]] = ...) -> None: ...

class StreamError(_message.Message):
    __slots__ = ("code", "message", "reason", "http_status", "type", "frame_idx", "retry_after_s")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    HTTP_STATUS_FIELD_NUMBER: _ClassVar[int]
    TYPE_FIELD_NUMBER: _ClassVar[int]
    FRAME_IDX_FIELD_NUMBER: _ClassVar[int]
    RETRY_AFTER_S_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    reason: str
    http_status: int
    type: str
    frame_idx: int
    retry_after_s: float
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ..., reason: _Optional[str] = ..., http_status: _Optional[int] = ..., type: _Optional[str] = ..., frame_idx: _Optional[int] = ..., retry_after_s: _Optional[float] = ...) -> None: ...

class GetModelRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("model_id", "method", "window", "points_per_frame", "code_dim", "anchor", "json")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    POINTS_PER_FRAME_FIELD_NUMBER: _ClassVar[int]
    CODE_DIM_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_FIELD_NUMBER: _ClassVar[int]
    JSON_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    method: str
    window: int
    points_per_frame: int
    code_dim: int
    anchor: str
    json: str
    def __init__(self, model_id: _Optional[str] = ..., method: _Optional[str] = ..., window: _Optional[int] = ..., points_per_frame: _Optional[int] = ..., code_dim: _Optional[int] = ..., anchor: _Optional[str] = ..., json: _Optional[str] = ...) -> None: ...
