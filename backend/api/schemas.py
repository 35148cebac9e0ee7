"""Request and response schemas: separate Create / Update / Public models per resource.

Metres and radians in the `map` frame. Non-finite numbers are refused everywhere
(`allow_inf_nan=False`) and unknown fields are errors, so a typo never silently does nothing.
"""
from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints, model_validator

from backend.localization.frames import wrap_angle

Metres = Annotated[float, Field(ge=-1000.0, le=1000.0)]
# Any angle a person types (270°, −90° in radians, 4.0) is stored wrapped to (−π, π] as
# DESIGN.md's frames say, so every reader sees one value for one direction.
Radians = Annotated[float, Field(ge=-100.0, le=100.0), AfterValidator(lambda a: float(wrap_angle(a)))]
TableNumber = Annotated[int, Field(ge=1, le=999)]
Colour = Annotated[str, StringConstraints(pattern=r"^#[0-9a-fA-F]{6}$")]
TagUid = Annotated[str, StringConstraints(pattern=r"^[0-9a-fA-F]{2,32}$")]


class Strict(BaseModel):
    # strict: a JSON number is a number and nothing else is — true is not table 1 and "5.0" is not 5.0
    # metres (as normalize_walls refuses "12"); an integer is still a valid float (1 metre).
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


# -- tables ------------------------------------------------------------------------------------
class TableCreate(Strict):
    number: TableNumber
    x: Metres
    y: Metres
    radius: Annotated[float, Field(gt=0, le=5.0)]
    sign_height: Annotated[float, Field(gt=0, le=4.0)]
    sign_yaw: Radians
    sign_diameter: Annotated[float, Field(gt=0, le=2.0)] | None = None
    sign_colour: Colour | None = None


class TableUpdate(Strict):
    x: Metres | None = None
    y: Metres | None = None
    radius: Annotated[float, Field(gt=0, le=5.0)] | None = None
    sign_height: Annotated[float, Field(gt=0, le=4.0)] | None = None
    sign_yaw: Radians | None = None
    sign_diameter: Annotated[float, Field(gt=0, le=2.0)] | None = None
    sign_colour: Colour | None = None


class TablePublic(BaseModel):
    number: int
    x: float
    y: float
    radius: float
    sign_height: float
    sign_yaw: float
    sign_diameter: float
    sign_colour: str | None = None


# -- tags --------------------------------------------------------------------------------------
class TagCreate(Strict):
    uid: TagUid
    x: Metres
    y: Metres


class TagUpdate(Strict):
    x: Metres | None = None
    y: Metres | None = None


class TagPublic(BaseModel):
    uid: str
    x: float
    y: float


class TagGrid(Strict):
    """A rectangular grid of tags, x0..x1 × y0..y1 inclusive at `spacing`; with `relative_to_pantry`
    the corners are in the pantry's frame: x along `yaw` (the service face's outward normal,
    the depth direction), y along the face (the width direction), origin at the pantry's centre."""
    x0: Metres
    y0: Metres
    x1: Metres
    y1: Metres
    # no closer than one tag's side (rfid.TAG_SIZE, 28 mm): closer tags would lie on each other,
    # which map validation refuses (tag_overlap)
    spacing: Annotated[float, Field(ge=0.028, le=5.0)]
    relative_to_pantry: bool = False
    uid_prefix: Annotated[str, StringConstraints(pattern=r"^[0-9a-fA-F]{0,24}$")] = "7a"


# -- pantry ------------------------------------------------------------------------------------
class Pantry(Strict):
    x: Metres
    y: Metres
    yaw: Radians
    width: Annotated[float, Field(gt=0, le=50.0)]
    depth: Annotated[float, Field(gt=0, le=50.0)]


# -- the whole map -----------------------------------------------------------------------------
class MapImport(Strict):
    # Shown on the dashboard, in file names and logs: printable text, no control characters (NUL, newlines).
    name: Annotated[str, StringConstraints(min_length=1, max_length=200, pattern=r"^[^\x00-\x1f\x7f-\x9f]+$")] = "restaurant"
    sign_diameter: Annotated[float, Field(gt=0, le=2.0)] = 0.30
    tables: list[TableCreate] = []
    tags: list[TagCreate] = []
    pantry: Pantry | None = None
    walls: list = []                # segments [x0, y0, x1, y1] (other shapes are normalised)
    version: int | None = None      # ignored on import (an export read back in carries it)
    message: Annotated[str, StringConstraints(max_length=500)] = ""


class MapPublic(BaseModel):
    version: int
    name: str
    sign_diameter: float
    tables: list[dict]
    tags: list[TagPublic]
    pantry: dict | None
    walls: list[list[float]]


class MapVersion(BaseModel):
    version: int
    created_at: str
    author: str | None
    message: str
    based_on: int | None
    active: bool


class Problem(BaseModel):
    kind: str
    message: str
    table: int | None = None
    tag: str | None = None
    other: int | str | None = None     # the other table or tag of a pair (an overlap)


class ValidationResult(BaseModel):
    ok: bool
    problems: list[dict]


# -- auth and users ----------------------------------------------------------------------------
Role = Literal["viewer", "editor", "admin"]


class Login(Strict):
    name: Annotated[str, StringConstraints(min_length=1, max_length=64)]
    token: Annotated[str, StringConstraints(min_length=1, max_length=200)]


class Me(BaseModel):
    name: str
    role: Role


class Session(BaseModel):
    """Who is logged in: `user` is null for an anonymous caller."""
    user: Me | None


class UserCreate(Strict):
    name: Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9._-]{1,64}$")]
    role: Role


class UserPublic(BaseModel):
    name: str
    role: Role
    created_at: str | None = None


class UserCreated(BaseModel):
    name: str
    role: Role
    token: str


# -- robots ------------------------------------------------------------------------------------
class Pose(BaseModel):
    """DESIGN.md's pose: SE(2) in `map` with its 3×3 covariance (row-major) over (x, y, yaw)."""
    robot: str
    stamp: float
    frame: Literal["map"] = "map"
    x: float
    y: float
    yaw: float
    cov: list[float]
    mode: str | None = None
    sources: list = []


class RobotSummary(BaseModel):
    id: str
    name: str
    mode: str
    pose: Pose | None


class StoredRobotConfig(BaseModel):
    """What the store holds for a robot (what its next start begins from), apart from its
    geometry: the device configuration and whether a stereo calibration is stored."""
    devices: dict
    calibration_stored: bool
    updated_at: str | None = None


class RobotDetail(RobotSummary):
    geometry: dict | None
    devices: dict = Field(description="device health of the running pipeline (empty when none runs); the stored "
                                      "device configuration is `stored.devices`")
    running: bool
    stored: StoredRobotConfig | None = None


class SetPose(Strict):
    x: Metres
    y: Metres
    yaw: Radians
    sigma_xy: Annotated[float, Field(gt=0, le=10.0)] = 0.10
    sigma_yaw: Annotated[float, Field(gt=0, le=3.2)] = 0.10


Vec2 = Annotated[list[Annotated[float, Field(ge=-5.0, le=5.0)]], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[Annotated[float, Field(ge=-5.0, le=5.0)]], Field(min_length=3, max_length=3)]


class RfidReaders(Strict):
    left: Vec2
    middle: Vec2
    right: Vec2


class Head(Strict):
    base_to_pan: Vec3
    pan_to_camera: Vec3


class RobotGeometry(BaseModel):
    """DESIGN.md's robot file (metres, base_link); other keys (calibration, map file names) are kept."""
    model_config = ConfigDict(extra="allow", allow_inf_nan=False, strict=True)
    wheel_radius: Annotated[float, Field(gt=0, le=1.0)]
    wheel_base: Annotated[float, Field(gt=0, le=3.0)]
    ticks_per_rev: Annotated[int, Field(gt=0, le=10_000_000)]
    rfid_readers: RfidReaders
    head: Head


# Bounds on the free-form JSON a robot configuration may carry (the geometry's extra keys, the device
# configuration): nesting deeper than this, or more values than this, is no robot file and would make
# every later read of the robot fail to serialise (a 500 for everyone) once stored.
FREE_FORM_MAX_DEPTH = 16
FREE_FORM_MAX_ITEMS = 10_000


def _free_form_problem(value, where: str) -> str | None:
    """Why a free-form JSON value cannot be stored (too deep, too large, not finite), or None.
    Iterative, so a value nested thousands deep is refused, not a RecursionError."""
    stack, seen = [(value, where, 0)], 0
    while stack:
        item, path, depth = stack.pop()
        seen += 1
        if seen > FREE_FORM_MAX_ITEMS:
            return f"{where} holds more than {FREE_FORM_MAX_ITEMS} values; keep free-form fields small"
        if depth > FREE_FORM_MAX_DEPTH:
            return f"{path} is nested more than {FREE_FORM_MAX_DEPTH} levels deep"
        if isinstance(item, float) and not math.isfinite(item):
            return f"{path} must be a finite number"
        if isinstance(item, dict):
            stack.extend((v, f"{path}.{k}", depth + 1) for k, v in item.items())
        elif isinstance(item, list):
            stack.extend((v, f"{path}.{i}", depth + 1) for i, v in enumerate(item))
    return None


class RobotConfig(Strict):
    geometry: RobotGeometry
    devices: dict = {}
    calibration: Annotated[str, StringConstraints(max_length=200_000)] | None = None   # OpenCV FileStorage YAML

    @model_validator(mode="after")
    def _finite(self):
        # allow_inf_nan covers the declared fields only: the geometry's extra keys and the device
        # configuration are free-form JSON, and SQLite's json_valid() refuses NaN (a 500, before).
        for where, value in (("geometry", self.geometry.model_extra or {}), ("devices", self.devices)):
            for key, item in value.items():
                problem = _free_form_problem(item, f"{where}.{key}")
                if problem:
                    raise ValueError(problem)
        return self


# -- errors (what every error answer carries; see backend/api/openapi_doc.py) -----------------------
class ErrorItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ErrorBody(BaseModel):
    """Every error: `detail` is a message a person can act on."""
    detail: str


class InvalidBody(ErrorBody):
    """422: `errors` for a request that does not fit the schema (one per field, with its place), or
    `problems` for a map the request would leave invalid (one per problem, naming the table or tag)."""
    errors: list[ErrorItem] | None = None
    problems: list[Problem] | None = None


class ConflictBody(ErrorBody):
    """409 on a stale If-Match: both versions, so the client can redo its change on the current one.
    (Other 409s — a user that exists, the last admin — carry `detail` only.)"""
    your_version: int | None = None
    current_version: int | None = None
    yours: dict | None = None
    current: dict | None = None
