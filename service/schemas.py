"""Request and response models of API v1 (``XCreate`` in, ``XPublic`` out).

Every request model refuses unknown fields and non-finite numbers, and bounds every number and
string, so a malformed request is a 422 that names the field rather than a surprise later.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, StringConstraints, model_validator

ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
"""Driver and vehicle ids: 1-64 letters, digits, '.', '_' or '-', starting with a letter or digit."""

DriverId = Annotated[str, StringConstraints(pattern=ID_PATTERN)]
VehicleId = Annotated[str, StringConstraints(pattern=ID_PATTERN)]
JunctionId = Annotated[str, StringConstraints(min_length=1, max_length=256, pattern=r"^\S+$")]
EdgeId = Annotated[str, StringConstraints(min_length=1, max_length=256, pattern=r"^\S+$")]

#: Coordinates in the net's frame are metres from its origin; nothing on Earth is further than this.
MAX_XY_M = 1e8


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class _Response(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=True)


# ---- locations -----------------------------------------------------------------------------------


class LonLat(_Request):
    """A WGS84 point, snapped to the nearest junction."""

    lon: float = Field(ge=-180, le=180)
    lat: float = Field(ge=-90, le=90)


class XY(_Request):
    """A point in the network's frame (metres, as in the .net.xml), snapped to the nearest junction."""

    x: float = Field(ge=-MAX_XY_M, le=MAX_XY_M)
    y: float = Field(ge=-MAX_XY_M, le=MAX_XY_M)


Location = JunctionId | LonLat | XY


class SnappedPublic(_Response):
    """Where a requested location landed on the network."""

    junction: str
    requested: str | dict[str, float]
    distance_m: float
    """Distance from the requested point to the junction (0 for a junction id)."""
    x: float
    y: float
    lon: float | None
    lat: float | None


Attribute = Literal["road_type", "lanes", "complexity", "traffic"]


class PreferencesCreate(_Request):
    """An explicit preference vector p and the attributes the driver prioritises."""

    road_type: Literal["straight", "curved"]
    lanes: Literal["one", "two", "three"]
    complexity: Literal["simple", "complex"]
    traffic: Literal["low", "high"]
    priorities: list[Attribute] = Field(default_factory=list, max_length=4)


# ---- routes ------------------------------------------------------------------------------------


class RouteCreate(_Request):
    """A route request: where from, where to, and optionally who drives and in which vehicle."""

    source: Location
    destination: Location
    driver_id: DriverId | None = None
    """Selects the model by the driver's stored preference; unknown drivers get the generic model."""
    vehicle_id: VehicleId | None = None
    """Registers the route as this vehicle's trip, for telemetry and re-plans."""
    k: StrictInt | None = Field(default=None, ge=1, le=8)
    """Candidate paths to score (the node's default when absent); a JSON integer, not true or "3"."""
    preferences: PreferencesCreate | None = None
    """An operator's what-if: plan as for a driver with this explicit vector (operator keys only,
    and with neither ``driver_id`` nor ``vehicle_id``); nothing is stored."""


class RouteGeometry(_Response):
    edges: list[str]
    junctions: list[str]
    geometry: list[list[float]]
    """Polyline of [lon, lat] pairs (``geometry_crs`` "lonlat"), or [x, y] metres ("xy")."""
    geometry_crs: Literal["lonlat", "xy"]
    length_m: float
    route_ideal_time_s: float
    """This route's free-flow seconds (length / speed limit, and the junctions' free-flow crossing)."""
    request_ideal_time_s: float
    """Ti of the request: the least free-flow seconds to the destination over any route; the
    reward's time term compares the route's cost Ta (the searches' cycle-averaged cost) with it."""
    eta_s: float
    """Seconds to the destination: the route walked in time on the live state (docs/eta.md)."""


class ModelChoicePublic(_Response):
    id: str
    version: int
    kind: str
    similarity: float | None
    """Cosine similarity of the driver to the chosen preference model; None for the generic model."""


class CandidatePublic(_Response):
    edges: list[str]
    q_value: float
    eta_s: float
    route_ideal_time_s: float
    length_m: float
    chosen: bool


class SnapshotInfoPublic(_Response):
    seq: int
    sim_time: float
    age_s: float
    stale: bool


class TripRef(_Response):
    vehicle_id: str
    plan_id: int
    registered: bool
    """False when the trip store could not be reached; the route is still valid."""


class TripPublic(_Response):
    """A vehicle's current trip: its latest plan (``service.stores.base.TripRecord``)."""

    vehicle_id: str
    plan_id: int
    edges: list[str]
    edge_times: list[float]
    """Seconds per edge of the ETA walk at plan time (what ETA re-plans compare against)."""
    driver_id: str | None
    destination: str
    """The destination junction id."""
    reason: str
    """Why this plan was made: "initial" (a route request), or a re-plan's reason (deviation, eta, behaviour)."""
    model: str
    """The bundle that chose it, as id@version."""
    planned_seq: int
    """The snapshot seq it was planned on."""
    updated_at: float
    """Unix seconds when it was planned."""


class RoutePublic(_Response):
    """A planned route with everything that went into choosing it."""

    source: SnappedPublic
    destination: SnappedPublic
    route: RouteGeometry
    reward: dict[str, float | None]
    model: ModelChoicePublic
    candidates: list[CandidatePublic]
    snapshot: SnapshotInfoPublic
    trip: TripRef | None = None
    degraded: list[str] = Field(default_factory=list)
    """What the node had to do without (e.g. the driver's profile while its store was down)."""


# ---- drivers ------------------------------------------------------------------------------------


class PreferencesPublic(_Response):
    """A driver's stored profile: the explicit vector, the derived one, and which is used."""

    driver_id: str
    explicit: dict[str, Any] | None
    derived: dict[str, Any] | None
    """The profile identified from trajectories: preferences, confidence per attribute, counts."""
    effective: dict[str, Any] | None
    """The vector model selection uses: the explicit one, else a complete derived one, else none (generic model)."""
    updated_at: float


class JobPublic(_Response):
    """A background trajectory profiling job."""

    job_id: str
    driver_id: str
    status: Literal["pending", "running", "done", "failed"]
    created_at: float
    finished_at: float | None = None
    error: str | None = None
    report: dict[str, Any] | None = None
    profile: PreferencesPublic | None = None


class TrajectoryResultPublic(_Response):
    """The outcome of a trajectory upload profiled at once."""

    driver_id: str
    report: dict[str, Any]
    profile: PreferencesPublic


# ---- vehicles --------------------------------------------------------------------------------


class TelemetryCreate(_Request):
    """One live sample: where the vehicle is (an edge or a point) and how it drives (Table II fields)."""

    edge: EdgeId | None = None
    position: LonLat | XY | None = None
    timestamp: float | None = Field(default=None, ge=0, le=1e11)
    """Seconds on the vehicle's clock; samples must increase. The server's clock when absent."""
    speed: float = Field(default=0.0, ge=0, le=100)
    """Longitudinal speed, m/s."""
    longitudinal_acceleration: float = Field(default=0.0, ge=-50, le=50)
    lateral_acceleration: float = Field(default=0.0, ge=-50, le=50)
    time_headway: float | None = Field(default=None, ge=0, le=1e4)
    """Seconds to the leader; null or absent when there is none."""

    @model_validator(mode="after")
    def _one_location(self) -> "TelemetryCreate":
        if (self.edge is None) == (self.position is None):
            raise ValueError("give exactly one of 'edge' (an edge id) or 'position' ({lon, lat} or {x, y})")
        return self


class PlanPublic(_Response):
    """A plan pushed to a vehicle (and returned by the telemetry call that caused it)."""

    type: Literal["plan"] = "plan"
    vehicle_id: str
    plan_id: int
    reason: str
    """"initial", "deviation", "behaviour" or "eta"."""
    created_at: float
    route: RoutePublic


class TelemetryPublic(_Response):
    vehicle_id: str
    edge: str
    on_route: bool
    arrived: bool
    replanned: bool
    reason: str | None = None
    plan: PlanPublic | None = None
    behaviour: dict[str, Any] | None = None


# ---- models ----------------------------------------------------------------------------------


class ModelPublic(_Response):
    """One uploaded bundle version."""

    id: str
    version: int
    ref: str
    kind: str
    sha256: str
    uploaded_at: float
    active: bool
    serving: bool
    """Whether this worker's planner runs it right now (follows ``active`` within a second)."""
    attribute_vector: dict[str, str] | None = None
    priorities: list[str] = Field(default_factory=list)
    reward_weights: dict[str, float]
    k: int
    training: dict[str, Any]


class ModelIdPublic(_Response):
    """All versions of one bundle id, with the active and the rollback version."""

    id: str
    active_version: int | None
    previous_version: int | None
    versions: list[ModelPublic]


class ActivationPublic(_Response):
    id: str
    active_version: int
    previous_version: int | None


# ---- ops --------------------------------------------------------------------------------------


class EdgeListingPublic(_Response):
    """Every edge as the operator map draws it: one array per field, in the network's edge order
    (the order of ``GET /v1/state/events``' per-edge arrays)."""

    crs: Literal["lonlat", "xy"]
    """``coords`` are lon/lat pairs, or x/y metres in the net's frame (no geo-reference)."""
    ids: list[str]
    lanes: list[int]
    speed_limit: list[float]
    length_m: list[float]
    signalised: list[bool]
    offsets: list[int]
    """E + 1 point indices: edge i's polyline is points ``offsets[i]`` to ``offsets[i + 1] - 1``."""
    coords: list[float]
    """Every polyline's points, flat: x0, y0, x1, y1, ..."""


class NetworkPublic(_Response):
    fingerprint: str
    mode: Literal["embedded", "edge"]
    period: str
    georeferenced: bool
    bounds_xy: list[float]
    bounds_lonlat: list[float] | None
    summary: dict[str, Any]
    junctions: list[dict[str, Any]] | None = None
    edges: EdgeListingPublic | None = None
