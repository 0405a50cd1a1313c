"""Every setting of the routing service, read once from the environment (prefix ``EDGEROUTE_``).

``REDIS_URL`` (no prefix) switches from embedded mode (stores in memory, the SUMO bridge in a child
process the service supervises) to edge-node mode (state, stores and push on Redis, a separate
``edgeroute bridge`` process, any number of workers). API keys are comma-separated lists:
``EDGEROUTE_VEHICLE_KEYS="KEY1=driver-a:car-1+car-2,KEY2"`` (vehicle keys, optionally bound to a
driver, whose profile alone a bound key may touch, and to the only vehicle ids they may use) and ``EDGEROUTE_OPERATOR_KEYS="KEY3,KEY4"`` (bundles and any
driver). With no key configured, only anonymous loopback clients are allowed
(``EDGEROUTE_ANONYMOUS_LOOPBACK``, on by default).
Design notes: docs/architecture.md#service-settings
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AliasChoices, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.errors import SettingsError
from service.schemas import ID_PATTERN

#: A key shorter than this is guessable; the service refuses to start with one.
MIN_KEY_LENGTH = 16

DEFAULT_SIMILARITY_THRESHOLD = 0.7
"""Least similarity at which a preference bundle serves a driver (``EDGEROUTE_SIMILARITY_THRESHOLD``;
``service.planner`` uses it when no threshold is passed). Similarity is the weighted share of
matching attributes: with the paper's two priorities (weights 2, 2, 1, 1) one unprioritised mismatch
scores 5/6 and still passes, one prioritised mismatch scores 4/6 and falls back to the generic model;
without priorities one mismatch of four scores 0.75 and passes."""

DEFAULT_REPLAN_ETA_MARGIN = 0.5
"""ETA margin (``EDGEROUTE_REPLAN_ETA_MARGIN``; ``service.replan`` uses it when no margin is passed):
a remaining route more than 50 % slower than both its free-flow time and its planned time is
re-planned. Each new route costs the driver some attention, so only a clear slowdown earns one."""

#: What a state namespace may be: models.keys refuses ':' and whitespace, this keeps it to plain names.
STATE_NAMESPACE_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"


def load_settings() -> "Settings":
    """``Settings()`` from the environment, with a one-line SettingsError instead of a traceback."""
    from pydantic import ValidationError

    try:
        return Settings()
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "settings"
        raise SettingsError(f"invalid service setting {where}: {first['msg']} (see service/settings.py for the variables)") from None


def _split_list(value: Any) -> Any:
    if isinstance(value, str):
        return [part.strip() for part in value.split(",") if part.strip()]
    return value


RouteChoice = Literal["model", "greedy", "fastest", "shortest"]


class Settings(BaseSettings):
    """The service's configuration; see the module docstring for the environment variables."""

    model_config = SettingsConfigDict(env_prefix="EDGEROUTE_", extra="ignore", frozen=True)

    redis_url: str | None = Field(default=None, validation_alias=AliasChoices("REDIS_URL", "EDGEROUTE_REDIS_URL"))
    """Redis for live state, stores and push (edge-node mode); None runs everything in this process."""
    scenario_dir: Path = Path("scenarios/default")
    """Scenario folder whose network this node serves (built with the default layout when missing in embedded mode)."""
    period: str = "afternoon"
    """Demand period the embedded bridge simulates."""
    bundles_dir: Path = Path("bundles/default")
    """Shipped bundles (``*.bundle``) loaded and activated at start when the registry is empty."""
    bridge: bool = True
    """Run the SUMO bridge in a thread in embedded mode; off, the roads are free-flow and marked stale."""
    build_scenario: bool = True
    """Build the default scenario into ``scenario_dir`` when it does not exist (embedded mode only)."""
    bridge_speed: float = Field(default=1.0, gt=0, le=1000)
    """Simulated seconds per wall-clock second for the embedded bridge (1 = real time)."""

    vehicle_api_keys: Annotated[dict[str, str], NoDecode] = Field(default_factory=dict, validation_alias=AliasChoices("EDGEROUTE_VEHICLE_KEYS", "vehicle_api_keys"))
    """Vehicle keys mapped to their binding: the driver id ("" when unbound), optionally followed by
    ``:`` and the vehicle ids the key may use, joined by ``+`` (``vehicle_binding`` parses it)."""
    operator_api_keys: Annotated[frozenset[str], NoDecode] = Field(default_factory=frozenset, validation_alias=AliasChoices("EDGEROUTE_OPERATOR_KEYS", "operator_api_keys"))
    """Operator keys: models and every driver."""
    anonymous_loopback: bool = True
    """With no keys configured, treat requests from 127.0.0.0/8 and ::1 as an operator's."""

    max_body_bytes: int = Field(default=64 * 1024, ge=1024, le=16 * 1024 * 1024)
    """Largest JSON request body (and WebSocket message); bigger ones get 413."""
    max_upload_bytes: int = Field(default=64 * 1024 * 1024, ge=1024, le=1024 * 1024 * 1024)
    """Largest bundle or trajectory upload; bigger ones get 413."""
    async_upload_bytes: int = Field(default=1024 * 1024, ge=0)
    """Trajectory uploads larger than this are profiled in the background and answered 202 with a job."""
    listed_vehicles_only: bool = False
    """Vehicle keys may use only the vehicle ids EDGEROUTE_VEHICLE_KEYS lists for them (``KEY=DRIVER:V1+V2``):
    no id is first come, first served, so no key can claim or probe an id of another's."""
    vehicle_owner_ttl_s: float = Field(default=86_400.0, ge=60, le=30 * 86_400)
    """How long a vehicle id stays registered to the key that first used it, after its last use
    (a route, telemetry, a stream opened): an id nobody uses for this long can be claimed again."""
    trip_ttl_s: float = Field(default=86_400.0, ge=60, le=30 * 86_400)
    """How long a vehicle's trip and plan-id counter are kept after its last plan: vehicles that stop
    reporting do not leave their trips in the store for good."""
    arrived_trip_ttl_s: float = Field(default=900.0, ge=1, le=30 * 86_400)
    """How long a trip is kept once its vehicle reported its last edge (it may reconnect and read it)."""
    job_ttl_s: float = Field(default=86_400.0, ge=60, le=30 * 86_400)
    """How long a background job's record (status, and its report and profile once done) is kept
    after its last change: a day is long enough for a client to come back and poll a finished job,
    and short enough that the records of every upload do not pile up in the store. It should also
    outlast the longest job, whose "running" record is not rewritten until it ends. Rounded up to
    whole seconds (Redis ``EX``)."""

    traffic_history_interval_s: float = Field(default=60.0, gt=0, le=3600)
    """The node keeps a row of every edge's occupancy and travel time this often (the bridge's clock),
    the traffic that uploaded histories are profiled against (docs/trajectories.md#traffic-for-uploads)."""
    traffic_history_hours: float = Field(default=6.0, ge=0, le=48)
    """How many hours of those rows the node keeps (0: none; uploads then use their own occupancy column)."""

    stale_after_s: float = Field(default=10.0, gt=0, le=3600)
    """Live state older than this (wall clock) is stale: routes say so and /readyz is false."""
    redis_timeout_s: float = Field(default=0.5, gt=0, le=30)
    """Socket timeout of one Redis call; a route gives up on a store after twice this."""
    similarity_threshold: float = Field(default=DEFAULT_SIMILARITY_THRESHOLD, ge=0, le=1)
    """Least cosine similarity between a driver and a preference bundle for that bundle to be chosen."""
    replan_eta_margin: float = Field(default=DEFAULT_REPLAN_ETA_MARGIN, gt=0, le=10)
    """Re-plan when the ETA along the remaining route exceeds its ideal time by this fraction."""
    replan_min_gain: float = Field(default=0.1, ge=0, lt=1)
    """An ETA re-plan is pushed only when its route saves more than this fraction of the remaining
    route's ETA (re-plans for a deviation or a change of behaviour always are)."""
    replan_cooldown_s: float = Field(default=15.0, ge=0, le=3600)
    """Least wall time between two ETA-triggered re-plans of one vehicle (stops re-plan storms in a jam)."""
    max_in_flight: int = Field(default=8, ge=1, le=100_000)
    """HTTP requests one worker serves at once; more get 503 with Retry-After (event streams and
    probes are not counted). A worker plans one route at a time on its event loop, so a deeper
    queue adds no throughput, only waiting: on a slow machine 32 queued routes outlast a client's
    1 s patience (bench/overload.py)."""
    max_snap_distance_m: float = Field(default=500.0, gt=0, le=100_000)
    """A route's point further than this from every junction is refused (422): not on this network."""
    route_choice: RouteChoice = "model"
    """How a route is chosen among the K candidates: ``model`` (the active models' Q-values), or,
    as baselines for side-by-side evaluation, ``greedy`` (the best immediate reward under the
    selected model's weights), ``fastest`` (the least ETA) or ``shortest`` (the least length)."""
    load_charge_s: float = Field(default=0.6, ge=0, le=60)
    """Seconds a ``model`` or ``greedy`` route pays on an edge per lane for each running vehicle
    still to drive it (``models.paths.load_charge``), so a node that routes much of the traffic
    spreads it; 0 plans on the live state alone. ``fastest`` and ``shortest`` never pay it (they
    are the peers a navigation app stands for)."""
    load_charge_usage: Literal["snapshot", "trips"] = "snapshot"
    """Whose remaining routes the load charge counts: the snapshot's ``future_usage`` (SUMO's count of
    every running vehicle), or ``trips``, the running trips this worker planned (``service.usage``)."""
    k: int = Field(default=4, ge=1, le=8)
    """Candidate paths scored per route when the request does not say."""
    state_namespace: str = Field(default="default", pattern=STATE_NAMESPACE_PATTERN)
    """Redis key namespace shared with the bridge (``edgeroute:<namespace>:...``)."""

    registry_poll_s: float = Field(default=0.25, gt=0, le=0.5)
    """How often a worker polls the bundle registry's generation (activations show within 1 s)."""
    push_queue_size: int = Field(default=32, ge=1, le=10_000)
    """Plans waiting for one stream connection; a consumer that falls further behind is dropped."""
    push_send_timeout_s: float = Field(default=5.0, gt=0, le=120)
    """A stream connection that cannot take one message within this long is dropped."""
    sse_keepalive_s: float = Field(default=15.0, gt=0, le=300)
    """Seconds between SSE comment lines that keep idle proxies from closing the stream."""
    http: Literal["auto", "httptools", "h11"] = "auto"
    """uvicorn's HTTP parser for ``edgeroute serve``: auto takes httptools (C), h11 is the pure-Python
    fallback that fell behind under overload (bench/overload_h11.json)."""
    loop: Literal["auto", "uvloop", "asyncio"] = "auto"
    """uvicorn's event loop for ``edgeroute serve``: auto takes uvloop where it is installed."""
    shutdown_grace_s: float = Field(default=5.0, gt=0, le=300)
    """Seconds ``edgeroute serve`` waits at shutdown for open requests before it cancels them: event
    streams (a vehicle's, the operator map's) stay open for as long as their client listens."""
    state_event_interval_s: float = Field(default=1.0, ge=0.05, le=60)
    """Seconds between frames of ``GET /v1/state/events`` (the operator map's live overlay)."""
    torch_threads: int = Field(default=1, ge=1, le=64)
    """Intra-op threads per worker: one is fastest for a K-path inference and leaves cores to other workers."""

    @field_validator("vehicle_api_keys", mode="before")
    @classmethod
    def _parse_vehicle_keys(cls, value: Any) -> Any:
        value = _split_list(value)
        if isinstance(value, (list, tuple, set, frozenset)):
            parsed: dict[str, str] = {}
            for entry in value:
                key, _, driver = str(entry).partition("=")
                parsed[key.strip()] = driver.strip()
            return parsed
        return value

    @field_validator("operator_api_keys", mode="before")
    @classmethod
    def _parse_operator_keys(cls, value: Any) -> Any:
        return _split_list(value)

    @field_validator("redis_url", mode="before")
    @classmethod
    def _empty_url_is_none(cls, value: Any) -> Any:
        return None if isinstance(value, str) and not value.strip() else value

    @model_validator(mode="after")
    def _check_keys(self) -> "Settings":
        for key in list(self.vehicle_api_keys) + list(self.operator_api_keys):
            if len(key) < MIN_KEY_LENGTH:
                raise ValueError(
                    f"an API key of {len(key)} characters is too short to be safe; use at least {MIN_KEY_LENGTH} "
                    "(e.g. `python -c 'import secrets; print(secrets.token_urlsafe(24))'`)"
                )
        listed: dict[str, str] = {}
        for key, binding in sorted(self.vehicle_api_keys.items()):
            _, vehicles = vehicle_binding(binding)
            for vehicle_id in vehicles or ():
                if vehicle_id in listed:
                    raise ValueError(f"vehicle id {vehicle_id!r} is listed for two vehicle keys in EDGEROUTE_VEHICLE_KEYS; list each vehicle under one key")
                listed[vehicle_id] = key
        both = set(self.vehicle_api_keys) & set(self.operator_api_keys)
        if both:
            raise ValueError("a key is listed both as a vehicle key and as an operator key; give each role its own keys")
        return self

    @property
    def embedded(self) -> bool:
        return self.redis_url is None

    @property
    def keys_configured(self) -> bool:
        return bool(self.vehicle_api_keys or self.operator_api_keys)


def vehicle_binding(binding: str) -> tuple[str | None, frozenset[str] | None]:
    """(driver id or None, vehicle ids or None) of a vehicle key's binding, ``DRIVER[:V1+V2...]``.

    None for the vehicles: the key may use any id that no other key lists. ValueError names a bad id.
    """
    driver, colon, listed = binding.partition(":")
    driver = driver.strip()
    for what, value in (("driver id", driver), *(("vehicle id", v) for v in listed.split("+"))):
        if (value or (what == "vehicle id" and colon)) and not re.fullmatch(ID_PATTERN, value):
            raise ValueError(
                f"invalid {what} {value!r} in EDGEROUTE_VEHICLE_KEYS: ids are 1 to 64 letters, digits, '.', '_' or '-', starting with a letter or digit "
                "(KEY=DRIVER, KEY=DRIVER:VEHICLE+VEHICLE or KEY=:VEHICLE)"
            )
    vehicles = frozenset(v for v in listed.split("+")) if colon else None
    return driver or None, vehicles


NAMESPACE_RULE = "1 to 64 letters, digits, '_', '.' or '-'"


def check_state_namespace(value: str, what: str = "the state namespace") -> str:
    """``value`` if the service can follow it (``STATE_NAMESPACE_PATTERN``), else SettingsError."""
    if not re.fullmatch(STATE_NAMESPACE_PATTERN, value):
        raise SettingsError(f"invalid {what} {value!r}: it must be {NAMESPACE_RULE}")
    return value


def state_namespace_setting() -> str:
    """The namespace the service follows (``EDGEROUTE_STATE_NAMESPACE``, else the default).

    For ``edgeroute bridge``, which must publish where the service reads but has no use for the
    other settings: an API key only the service needs must not stop the bridge, so this reads the
    one variable, with ``Settings``' own default and pattern. SettingsError when it is invalid.
    """
    value = os.environ.get("EDGEROUTE_STATE_NAMESPACE", Settings.model_fields["state_namespace"].default)
    return check_state_namespace(value, "service setting EDGEROUTE_STATE_NAMESPACE")
