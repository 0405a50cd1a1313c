"""RFC 9457 problem details: every 4xx and 5xx the service sends is ``application/problem+json``.

A problem is ``{"type", "title", "status", "detail", "instance"}`` plus extension members (for
example ``errors`` on a 422). ``type`` is a relative URI naming the kind of problem
(``/problems/<slug>``), stable across versions so clients can branch on it.

Handlers registered by ``install_error_handlers``:

* ``HTTPException`` (routing's 404 and 405 included) keeps its status;
* ``RequestValidationError`` becomes 422 listing each field's problem (without echoing the input);
* ``EdgerouteError`` subclasses map by ``EDGEROUTE_ERROR_STATUS`` to 400/404/409/422/503;
* anything else is a bug: the traceback goes to the log, the client gets a generic 500.

The service's own errors are defined here, beside that table; those of ``models`` and
``simulator_bridge`` live in their ``errors`` modules.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from models.errors import (
    BundleError,
    EdgerouteError,
    NetworkError,
    NoActiveModelError,
    PreferenceError,
    RedisUnavailableError,
    RouteQueryError,
    ScenarioError,
    SnapshotFormatError,
    SnapshotMismatchError,
    TrajectoryError,
    UnknownJunctionError,
    UnreachableError,
)
from simulator_bridge.errors import ClosedLoopError, EvaluationError, FleetError, SyntheticDriverError, TrainConfigError

log = logging.getLogger("edgeroute.service")

PROBLEM_CONTENT_TYPE = "application/problem+json"

# ---- the service's own errors ----------------------------------------------------------------


class StoreUnavailableError(EdgerouteError):
    """The store's backend did not answer in time."""


class UnknownBundleError(EdgerouteError, KeyError):
    """An id@version that is not in the registry (activating it is impossible)."""

    def __init__(self, bundle_id: str, version: int) -> None:
        super().__init__(bundle_id, version)
        self.bundle_id = bundle_id
        self.version = version

    def __str__(self) -> str:
        return f"no bundle {self.bundle_id}@{self.version} in the registry; upload it first (POST /v1/models)"


class SubscriptionDroppedError(EdgerouteError):
    """A push subscriber fell so far behind that its queue filled up; it was dropped.

    Raised by the subscription's iterator. The connection should be closed; the client
    reconnects and gets new plans from then on (plan ids tell it what it missed).
    """


class BundleConflictError(EdgerouteError):
    """An id@version that is already in the registry."""


class SettingsError(EdgerouteError, ValueError):
    """A service setting (environment variable) that cannot be used."""


# ---- their HTTP statuses ------------------------------------------------------------------------

#: Status and problem slug of every user-facing error class, of models, simulator_bridge and the
#: service; the first match in this order wins (subclasses first). Errors that a request cannot
#: cause (settings, scenario builds, the simulator's commands) keep the default, 400 "bad-request".
EDGEROUTE_ERROR_STATUS: tuple[tuple[type[EdgerouteError], int, str], ...] = (
    (BundleConflictError, 409, "conflict"),
    (UnknownBundleError, 404, "not-found"),
    (StoreUnavailableError, 503, "store-unavailable"),
    (RedisUnavailableError, 503, "store-unavailable"),
    (NoActiveModelError, 503, "no-active-model"),
    (SnapshotMismatchError, 503, "state-mismatch"),
    (UnknownJunctionError, 422, "unknown-junction"),
    (UnreachableError, 422, "unreachable"),
    (RouteQueryError, 422, "bad-route-query"),
    (BundleError, 422, "bad-bundle"),
    (TrajectoryError, 422, "bad-trajectory"),
    (PreferenceError, 422, "bad-preference"),
    (NetworkError, 422, "bad-network"),
    (SubscriptionDroppedError, 400, "bad-request"),
    (SnapshotFormatError, 400, "bad-request"),
    (ScenarioError, 400, "bad-request"),
    (SettingsError, 400, "bad-request"),
    (EvaluationError, 400, "bad-request"),
    (TrainConfigError, 400, "bad-request"),
    (SyntheticDriverError, 400, "bad-request"),
    (FleetError, 400, "bad-request"),
    (ClosedLoopError, 400, "bad-request"),
)


class ProblemError(StarletteHTTPException):
    """An HTTP error with a problem ``type`` slug and extension members; raise it from handlers."""

    def __init__(
        self,
        status_code: int,
        detail: str,
        *,
        slug: str | None = None,
        headers: Mapping[str, str] | None = None,
        **extensions: Any,
    ) -> None:
        super().__init__(status_code=status_code, detail=detail, headers=dict(headers) if headers else None)
        self.slug = slug
        self.extensions = extensions


class BodyTooLargeError(ProblemError):
    """A request body over its limit (raised while it streams in)."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"the request body is over this endpoint's limit of {limit} bytes", slug="too-large", limit_bytes=limit)


def _slug_for(status: int) -> str:
    try:
        return HTTPStatus(status).phrase.lower().replace(" ", "-").replace("'", "")
    except ValueError:
        return "error"


def problem_body(status: int, detail: str, *, slug: str | None = None, instance: str | None = None, **extensions: Any) -> dict[str, Any]:
    """The problem document for ``status`` (``title`` is the status phrase)."""
    try:
        title = HTTPStatus(status).phrase
    except ValueError:
        title = "Error"
    body: dict[str, Any] = {"type": f"/problems/{slug or _slug_for(status)}", "title": title, "status": status, "detail": detail}
    if instance is not None:
        body["instance"] = instance
    body.update(extensions)
    return body


def problem_response(
    status: int,
    detail: str,
    *,
    slug: str | None = None,
    instance: str | None = None,
    headers: Mapping[str, str] | None = None,
    **extensions: Any,
) -> JSONResponse:
    """A ``JSONResponse`` with the problem document and the problem+json media type."""
    return JSONResponse(
        problem_body(status, detail, slug=slug, instance=instance, **extensions),
        status_code=status,
        media_type=PROBLEM_CONTENT_TYPE,
        headers=dict(headers) if headers else None,
    )


def status_of(exc: EdgerouteError) -> tuple[int, str]:
    """HTTP status and problem slug of a user-facing error (400 "bad-request" when unlisted)."""
    for cls, status, slug in EDGEROUTE_ERROR_STATUS:
        if isinstance(exc, cls):
            return status, slug
    return 400, "bad-request"


def _validation_errors(errors: Any) -> list[dict[str, Any]]:
    # Only where and what: the input and ctx may hold the client's data or objects that do not
    # serialise, and echoing a rejected body back helps nobody.
    cleaned = []
    for error in errors:
        cleaned.append(
            {
                "loc": [str(part) for part in error.get("loc", ())],
                "msg": str(error.get("msg", "")),
                "type": str(error.get("type", "")),
            }
        )
    return cleaned


def _instance(request: Request) -> str:
    return request.url.path


async def _http_exception(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    slug = getattr(exc, "slug", None)
    extensions = getattr(exc, "extensions", {})
    headers = exc.headers
    if exc.status_code == 405:
        # Starlette names the methods of the first route whose path matched; the path may have others.
        headers = {**(headers or {}), "Allow": ", ".join(allowed_methods(request))}
    return problem_response(exc.status_code, detail, slug=slug, instance=_instance(request), headers=headers, **extensions)


def allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app serves at this request's path (for a 405's ``Allow``)."""
    from starlette.routing import Match

    methods: set[str] = set()
    scope = {**request.scope, "method": "__ANY__"}
    pending = list(request.app.routes)
    while pending:
        route = pending.pop()
        nested = getattr(route, "original_router", None)
        if nested is not None:
            pending += nested.routes
            continue
        route_methods = getattr(route, "methods", None)
        if route_methods and route.matches(scope)[0] is not Match.NONE:
            methods |= set(route_methods)
    return sorted(methods)


#: Error statuses the API can answer on any operation, each as an RFC 9457 problem.
DOCUMENTED_PROBLEMS: dict[int, str] = {
    400: "Bad request (a body that does not parse)",
    401: "No valid API key",
    403: "The key may not do this",
    404: "Not found",
    409: "Conflict with the stored state",
    413: "The body is over the limit",
    422: "The request is well-formed but cannot be served as it stands",
    503: "A store, the live state or the models are not available; retry (Retry-After)",
}

PROBLEM_SCHEMA = {
    "type": "object",
    "description": "RFC 9457 problem details",
    "properties": {
        "type": {"type": "string"},
        "title": {"type": "string"},
        "status": {"type": "integer"},
        "detail": {"type": "string"},
        "instance": {"type": "string"},
    },
    "required": ["type", "title", "status", "detail"],
}


def document_problems(schema: dict[str, Any]) -> dict[str, Any]:
    """The OpenAPI document with every operation's error answers as application/problem+json
    (FastAPI documents only its own 422, as application/json)."""
    schema.setdefault("components", {}).setdefault("schemas", {})["Problem"] = PROBLEM_SCHEMA
    problem = {PROBLEM_CONTENT_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}
    for item in schema.get("paths", {}).values():
        for operation in item.values():
            responses = operation.setdefault("responses", {})
            for status, description in DOCUMENTED_PROBLEMS.items():
                entry = responses.setdefault(str(status), {"description": description})
                entry["content"] = problem
    return schema


async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = _validation_errors(exc.errors())
    first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
    where = ".".join(p for p in first["loc"] if p != "body") or "request"
    detail = f"{where}: {first['msg']}" + (f" ({len(errors)} problems in all)" if len(errors) > 1 else "")
    return problem_response(422, detail, slug="validation", instance=_instance(request), errors=errors)


async def _edgeroute(request: Request, exc: EdgerouteError) -> JSONResponse:
    status, slug = status_of(exc)
    if status >= 500:
        log.warning("%s %s: %s", request.method, request.url.path, exc)
    headers = {"Retry-After": "1"} if status == 503 else None
    return problem_response(status, str(exc), slug=slug, instance=_instance(request), headers=headers)


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return problem_response(500, "the server met an unexpected error; it has been logged", slug="internal", instance=_instance(request))


def install_error_handlers(app: FastAPI) -> None:
    """Register the problem+json handlers on ``app`` (see the module docstring), and document them."""
    build_schema = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = document_problems(build_schema())
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    app.add_exception_handler(StarletteHTTPException, _http_exception)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation)  # type: ignore[arg-type]
    app.add_exception_handler(EdgerouteError, _edgeroute)  # type: ignore[arg-type]
    app.add_exception_handler(Exception, _unexpected)


__all__ = [
    "BodyTooLargeError",
    "BundleConflictError",
    "EDGEROUTE_ERROR_STATUS",
    "PROBLEM_CONTENT_TYPE",
    "ProblemError",
    "SettingsError",
    "StoreUnavailableError",
    "SubscriptionDroppedError",
    "UnknownBundleError",
    "install_error_handlers",
    "problem_body",
    "problem_response",
    "status_of",
]
