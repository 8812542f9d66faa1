from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Viewpoint(_message.Message):
    __slots__ = ("azimuth", "elevation", "tilt", "distance")
    AZIMUTH_FIELD_NUMBER: _ClassVar[int]
    ELEVATION_FIELD_NUMBER: _ClassVar[int]
    TILT_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    azimuth: float
    elevation: float
    tilt: float
    distance: float
    def __init__(self, azimuth: _Optional[float] = ..., elevation: _Optional[float] = ..., tilt: _Optional[float] = ..., distance: _Optional[float] = ...) -> None: ...

class ViewpointDelta(_message.Message):
    __slots__ = ("azimuth", "elevation", "tilt")
    AZIMUTH_FIELD_NUMBER: _ClassVar[int]
    ELEVATION_FIELD_NUMBER: _ClassVar[int]
    TILT_FIELD_NUMBER: _ClassVar[int]
    azimuth: float
    elevation: float
    tilt: float
    def __init__(self, azimuth: _Optional[float] = ..., elevation: _Optional[float] = ..., tilt: _Optional[float] = ...) -> None: ...

class Tolerance(_message.Message):
    __slots__ = ("azimuth", "elevation", "tilt")
    AZIMUTH_FIELD_NUMBER: _ClassVar[int]
    ELEVATION_FIELD_NUMBER: _ClassVar[int]
    TILT_FIELD_NUMBER: _ClassVar[int]
    azimuth: float
    elevation: float
    tilt: float
    def __init__(self, azimuth: _Optional[float] = ..., elevation: _Optional[float] = ..., tilt: _Optional[float] = ...) -> None: ...

class Box(_message.Message):
    __slots__ = ("x0", "y0", "x1", "y1")
    X0_FIELD_NUMBER: _ClassVar[int]
    Y0_FIELD_NUMBER: _ClassVar[int]
    X1_FIELD_NUMBER: _ClassVar[int]
    Y1_FIELD_NUMBER: _ClassVar[int]
    x0: float
    y0: float
    x1: float
    y1: float
    def __init__(self, x0: _Optional[float] = ..., y0: _Optional[float] = ..., x1: _Optional[float] = ..., y1: _Optional[float] = ...) -> None: ...

class RawImage(_message.Message):
    __slots__ = ("rgb", "width", "height")
    RGB_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    rgb: bytes
    width: int
    height: int
    def __init__(self, rgb: _Optional[bytes] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class Image(_message.Message):
    __slots__ = ("encoded", "raw")
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    encoded: bytes
    raw: RawImage
    def __init__(self, encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ...) -> None: ...

class SessionOptions(_message.Message):
    __slots__ = ("image_size", "tau", "max_iterations", "coarse_hypotheses", "flip_hypotheses", "consensus_guard_deg", "max_jump_deg", "mirror_average")
    IMAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    TAU_FIELD_NUMBER: _ClassVar[int]
    MAX_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    COARSE_HYPOTHESES_FIELD_NUMBER: _ClassVar[int]
    FLIP_HYPOTHESES_FIELD_NUMBER: _ClassVar[int]
    CONSENSUS_GUARD_DEG_FIELD_NUMBER: _ClassVar[int]
    MAX_JUMP_DEG_FIELD_NUMBER: _ClassVar[int]
    MIRROR_AVERAGE_FIELD_NUMBER: _ClassVar[int]
    image_size: int
    tau: Tolerance
    max_iterations: int
    coarse_hypotheses: int
    flip_hypotheses: bool
    consensus_guard_deg: float
    max_jump_deg: float
    mirror_average: bool
    def __init__(self, image_size: _Optional[int] = ..., tau: _Optional[_Union[Tolerance, _Mapping]] = ..., max_iterations: _Optional[int] = ..., coarse_hypotheses: _Optional[int] = ..., flip_hypotheses: _Optional[bool] = ..., consensus_guard_deg: _Optional[float] = ..., max_jump_deg: _Optional[float] = ..., mirror_average: _Optional[bool] = ...) -> None: ...

class Timings(_message.Message):
    __slots__ = ("decode_ms", "features_ms", "coarse_ms", "render_ms", "inference_ms", "total_ms")
    DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    FEATURES_MS_FIELD_NUMBER: _ClassVar[int]
    COARSE_MS_FIELD_NUMBER: _ClassVar[int]
    RENDER_MS_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    decode_ms: float
    features_ms: float
    coarse_ms: float
    render_ms: float
    inference_ms: float
    total_ms: float
    def __init__(self, decode_ms: _Optional[float] = ..., features_ms: _Optional[float] = ..., coarse_ms: _Optional[float] = ..., render_ms: _Optional[float] = ..., inference_ms: _Optional[float] = ..., total_ms: _Optional[float] = ...) -> None: ...

class StepTimings(_message.Message):
    __slots__ = ("render_ms", "inference_ms", "total_ms")
    RENDER_MS_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    render_ms: float
    inference_ms: float
    total_ms: float
    def __init__(self, render_ms: _Optional[float] = ..., inference_ms: _Optional[float] = ..., total_ms: _Optional[float] = ...) -> None: ...

class Template(_message.Message):
    __slots__ = ("id", "category", "part_names", "symmetry_order", "licence", "description", "is_default")
    ID_FIELD_NUMBER: _ClassVar[int]
    CATEGORY_FIELD_NUMBER: _ClassVar[int]
    PART_NAMES_FIELD_NUMBER: _ClassVar[int]
    SYMMETRY_ORDER_FIELD_NUMBER: _ClassVar[int]
    LICENCE_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTION_FIELD_NUMBER: _ClassVar[int]
    IS_DEFAULT_FIELD_NUMBER: _ClassVar[int]
    id: str
    category: str
    part_names: _containers.RepeatedScalarFieldContainer[str]
    symmetry_order: int
    licence: str
    description: str
    is_default: bool
    def __init__(self, id: _Optional[str] = ..., category: _Optional[str] = ..., part_names: _Optional[_Iterable[str]] = ..., symmetry_order: _Optional[int] = ..., licence: _Optional[str] = ..., description: _Optional[str] = ..., is_default: _Optional[bool] = ...) -> None: ...

class ListTemplatesRequest(_message.Message):
    __slots__ = ("category",)
    CATEGORY_FIELD_NUMBER: _ClassVar[int]
    category: str
    def __init__(self, category: _Optional[str] = ...) -> None: ...

class ListTemplatesResponse(_message.Message):
    __slots__ = ("templates",)
    TEMPLATES_FIELD_NUMBER: _ClassVar[int]
    templates: _containers.RepeatedCompositeFieldContainer[Template]
    def __init__(self, templates: _Optional[_Iterable[_Union[Template, _Mapping]]] = ...) -> None: ...

class CreateSessionRequest(_message.Message):
    __slots__ = ("category", "template_id", "options")
    CATEGORY_FIELD_NUMBER: _ClassVar[int]
    TEMPLATE_ID_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    category: str
    template_id: str
    options: SessionOptions
    def __init__(self, category: _Optional[str] = ..., template_id: _Optional[str] = ..., options: _Optional[_Union[SessionOptions, _Mapping]] = ...) -> None: ...

class Session(_message.Message):
    __slots__ = ("session_id", "template_id", "options", "category")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    TEMPLATE_ID_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    CATEGORY_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    template_id: str
    options: SessionOptions
    category: str
    def __init__(self, session_id: _Optional[str] = ..., template_id: _Optional[str] = ..., options: _Optional[_Union[SessionOptions, _Mapping]] = ..., category: _Optional[str] = ...) -> None: ...

class CloseSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class CloseSessionResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class AlignRequest(_message.Message):
    __slots__ = ("session_id", "image", "box", "start", "tau", "max_iterations", "return_silhouette")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    START_FIELD_NUMBER: _ClassVar[int]
    TAU_FIELD_NUMBER: _ClassVar[int]
    MAX_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    RETURN_SILHOUETTE_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    image: Image
    box: Box
    start: Viewpoint
    tau: Tolerance
    max_iterations: int
    return_silhouette: bool
    def __init__(self, session_id: _Optional[str] = ..., image: _Optional[_Union[Image, _Mapping]] = ..., box: _Optional[_Union[Box, _Mapping]] = ..., start: _Optional[_Union[Viewpoint, _Mapping]] = ..., tau: _Optional[_Union[Tolerance, _Mapping]] = ..., max_iterations: _Optional[int] = ..., return_silhouette: _Optional[bool] = ...) -> None: ...

class AlignmentStep(_message.Message):
    __slots__ = ("index", "rendered", "delta", "updated", "timings", "hypothesis")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    RENDERED_FIELD_NUMBER: _ClassVar[int]
    DELTA_FIELD_NUMBER: _ClassVar[int]
    UPDATED_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    HYPOTHESIS_FIELD_NUMBER: _ClassVar[int]
    index: int
    rendered: Viewpoint
    delta: ViewpointDelta
    updated: Viewpoint
    timings: StepTimings
    hypothesis: int
    def __init__(self, index: _Optional[int] = ..., rendered: _Optional[_Union[Viewpoint, _Mapping]] = ..., delta: _Optional[_Union[ViewpointDelta, _Mapping]] = ..., updated: _Optional[_Union[Viewpoint, _Mapping]] = ..., timings: _Optional[_Union[StepTimings, _Mapping]] = ..., hypothesis: _Optional[int] = ...) -> None: ...

class HypothesisResult(_message.Message):
    __slots__ = ("index", "viewpoint", "score")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    VIEWPOINT_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    index: int
    viewpoint: Viewpoint
    score: float
    def __init__(self, index: _Optional[int] = ..., viewpoint: _Optional[_Union[Viewpoint, _Mapping]] = ..., score: _Optional[float] = ...) -> None: ...

class AlignResponse(_message.Message):
    __slots__ = ("viewpoint", "trajectory", "converged", "iterations", "coarse", "score", "timings", "silhouette_png", "template_id", "hypothesis", "guarded", "hypotheses", "reliability", "reliability_criterion_deg")
    VIEWPOINT_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    CONVERGED_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    COARSE_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    SILHOUETTE_PNG_FIELD_NUMBER: _ClassVar[int]
    TEMPLATE_ID_FIELD_NUMBER: _ClassVar[int]
    HYPOTHESIS_FIELD_NUMBER: _ClassVar[int]
    GUARDED_FIELD_NUMBER: _ClassVar[int]
    HYPOTHESES_FIELD_NUMBER: _ClassVar[int]
    RELIABILITY_FIELD_NUMBER: _ClassVar[int]
    RELIABILITY_CRITERION_DEG_FIELD_NUMBER: _ClassVar[int]
    viewpoint: Viewpoint
    trajectory: _containers.RepeatedCompositeFieldContainer[AlignmentStep]
    converged: bool
    iterations: int
    coarse: Viewpoint
    score: float
    timings: Timings
    silhouette_png: bytes
    template_id: str
    hypothesis: int
    guarded: bool
    hypotheses: _containers.RepeatedCompositeFieldContainer[HypothesisResult]
    reliability: float
    reliability_criterion_deg: float
    def __init__(self, viewpoint: _Optional[_Union[Viewpoint, _Mapping]] = ..., trajectory: _Optional[_Iterable[_Union[AlignmentStep, _Mapping]]] = ..., converged: _Optional[bool] = ..., iterations: _Optional[int] = ..., coarse: _Optional[_Union[Viewpoint, _Mapping]] = ..., score: _Optional[float] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ..., silhouette_png: _Optional[bytes] = ..., template_id: _Optional[str] = ..., hypothesis: _Optional[int] = ..., guarded: _Optional[bool] = ..., hypotheses: _Optional[_Iterable[_Union[HypothesisResult, _Mapping]]] = ..., reliability: _Optional[float] = ..., reliability_criterion_deg: _Optional[float] = ...) -> None: ...

class AlignStreamResponse(_message.Message):
    __slots__ = ("step", "result")
    STEP_FIELD_NUMBER: _ClassVar[int]
    RESULT_FIELD_NUMBER: _ClassVar[int]
    step: AlignmentStep
    result: AlignResponse
    def __init__(self, step: _Optional[_Union[AlignmentStep, _Mapping]] = ..., result: _Optional[_Union[AlignResponse, _Mapping]] = ...) -> None: ...

class EstimateRelativeViewpointRequest(_message.Message):
    __slots__ = ("session_id", "category", "frame", "reference", "frame_box", "reference_box", "tau", "max_iterations")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    CATEGORY_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    REFERENCE_FIELD_NUMBER: _ClassVar[int]
    FRAME_BOX_FIELD_NUMBER: _ClassVar[int]
    REFERENCE_BOX_FIELD_NUMBER: _ClassVar[int]
    TAU_FIELD_NUMBER: _ClassVar[int]
    MAX_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    category: str
    frame: Image
    reference: Image
    frame_box: Box
    reference_box: Box
    tau: Tolerance
    max_iterations: int
    def __init__(self, session_id: _Optional[str] = ..., category: _Optional[str] = ..., frame: _Optional[_Union[Image, _Mapping]] = ..., reference: _Optional[_Union[Image, _Mapping]] = ..., frame_box: _Optional[_Union[Box, _Mapping]] = ..., reference_box: _Optional[_Union[Box, _Mapping]] = ..., tau: _Optional[_Union[Tolerance, _Mapping]] = ..., max_iterations: _Optional[int] = ...) -> None: ...

class EstimateRelativeViewpointResponse(_message.Message):
    __slots__ = ("delta", "frame_viewpoint", "reference_viewpoint", "aligned", "timings")
    DELTA_FIELD_NUMBER: _ClassVar[int]
    FRAME_VIEWPOINT_FIELD_NUMBER: _ClassVar[int]
    REFERENCE_VIEWPOINT_FIELD_NUMBER: _ClassVar[int]
    ALIGNED_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    delta: ViewpointDelta
    frame_viewpoint: Viewpoint
    reference_viewpoint: Viewpoint
    aligned: bool
    timings: Timings
    def __init__(self, delta: _Optional[_Union[ViewpointDelta, _Mapping]] = ..., frame_viewpoint: _Optional[_Union[Viewpoint, _Mapping]] = ..., reference_viewpoint: _Optional[_Union[Viewpoint, _Mapping]] = ..., aligned: _Optional[bool] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class TransferPartsRequest(_message.Message):
    __slots__ = ("session_id", "image", "box", "viewpoint")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    VIEWPOINT_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    image: Image
    box: Box
    viewpoint: Viewpoint
    def __init__(self, session_id: _Optional[str] = ..., image: _Optional[_Union[Image, _Mapping]] = ..., box: _Optional[_Union[Box, _Mapping]] = ..., viewpoint: _Optional[_Union[Viewpoint, _Mapping]] = ...) -> None: ...

class TransferPartsResponse(_message.Message):
    __slots__ = ("label_png", "part_names", "viewpoint", "timings")
    LABEL_PNG_FIELD_NUMBER: _ClassVar[int]
    PART_NAMES_FIELD_NUMBER: _ClassVar[int]
    VIEWPOINT_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    label_png: bytes
    part_names: _containers.RepeatedScalarFieldContainer[str]
    viewpoint: Viewpoint
    timings: Timings
    def __init__(self, label_png: _Optional[bytes] = ..., part_names: _Optional[_Iterable[str]] = ..., viewpoint: _Optional[_Union[Viewpoint, _Mapping]] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...
