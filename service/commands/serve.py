"""``edgeroute serve``: the routing API on uvicorn.

Settings come from the environment (``service/settings.py``): without ``REDIS_URL`` the node runs
in embedded mode (one worker, the SUMO bridge in-process); with it, any number of workers share
the Redis stores and the state published by a separate ``edgeroute bridge``.
"""

from __future__ import annotations

import argparse
import logging


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 < value < 65536:
        raise argparse.ArgumentTypeError(f"port {value} is outside 1-65535")
    return value


def _workers(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of workers") from None
    if not 1 <= value <= 64:
        raise argparse.ArgumentTypeError(f"--workers must be between 1 and 64, got {value}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="serve the routing API (embedded mode, or an edge node with REDIS_URL)",
        description=(
            "Serves API v1 on uvicorn. Without REDIS_URL everything runs in this process: the default "
            "scenario (built if missing), the SUMO bridge in a thread, in-memory stores and the shipped "
            "bundles. With REDIS_URL the stores and live state are on Redis and --workers may be > 1. "
            "Other settings: EDGEROUTE_* variables (see service/settings.py)."
        ),
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0 in a container)")
    parser.add_argument("--port", type=_port, default=8000, help="port (default 8000)")
    parser.add_argument("--workers", type=_workers, default=1, help="worker processes (default 1; >1 needs REDIS_URL)")
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"), help="log level (default info)")
    parser.set_defaults(handler=run_serve)


def run_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.errors import SettingsError
    from service.settings import load_settings

    settings = load_settings()  # fail here, with one line, rather than in every worker
    if args.workers > 1 and settings.embedded:
        raise SettingsError(
            f"--workers {args.workers} needs REDIS_URL: in embedded mode the state, stores and SUMO bridge live in "
            "one process (libsumo allows one simulation per process); set REDIS_URL and run `edgeroute bridge --redis ...`"
        )
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    common = {
        "host": args.host, "port": args.port, "log_level": args.log_level, "proxy_headers": True,
        "timeout_graceful_shutdown": settings.shutdown_grace_s, "http": settings.http, "loop": settings.loop,
    }  # fmt: skip
    if args.workers > 1:
        from service.metrics import multiprocess_dir

        # Each worker process imports the app factory and reads the settings from the environment,
        # PROMETHEUS_MULTIPROC_DIR included: every worker's metrics go to files there.
        with multiprocess_dir():
            uvicorn.run("service.app:create_app", factory=True, workers=args.workers, **common)
    else:
        from service.app import create_app

        uvicorn.run(create_app(settings), **common)
    return 0
