"""Driving histories: the trajectory record format, fast CSV / JSON Lines parsing, bad-row reports.

One record is one telemetry sample with the paper's Table II fields (see docs/trajectories.md for
the full format). Records are held column-wise in numpy arrays (:class:`TrajectoryRecords`) so a
driver-month of 10 Hz data (about 1.6 million samples) parses in seconds; no per-row objects are
built beyond what the ``csv``/``json`` modules themselves produce.

Every row that cannot be used is counted in a :class:`ParseReport` with its line number and the
reason, never dropped silently. A file with no usable rows raises :class:`TrajectoryError`.
"""

from __future__ import annotations

import csv
import gzip
import heapq
import io
import json
import math
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from models.atomic_write import open_atomic
from models.errors import TrajectoryError
from models.network import RoadNetwork

if TYPE_CHECKING:
    from models.map_matching import MapMatchingConfig

TIMESTAMP = "timestamp"
LONGITUDINAL_POSITION = "longitudinal_position"
LATERAL_POSITION = "lateral_position"
LONGITUDINAL_ACCELERATION = "longitudinal_acceleration"
LATERAL_ACCELERATION = "lateral_acceleration"
TIME_HEADWAY = "time_headway"
LONGITUDINAL_SPEED = "longitudinal_speed"

#: Table II fields, in the paper's order; every record must carry all of them.
REQUIRED_FIELDS: tuple[str, ...] = (
    TIMESTAMP,
    LONGITUDINAL_POSITION,
    LATERAL_POSITION,
    LONGITUDINAL_ACCELERATION,
    LATERAL_ACCELERATION,
    TIME_HEADWAY,
    LONGITUDINAL_SPEED,
)
#: Where the sample was taken: an edge id, or a position in the net's frame, or WGS84.
LOCATION_FIELDS: tuple[str, ...] = ("edge", "x", "y", "lon", "lat")
#: Optional: edge occupancy (fraction 0-1) seen by the vehicle, and a trip id.
OPTIONAL_FIELDS: tuple[str, ...] = ("occupancy", "trip")
ALL_FIELDS: tuple[str, ...] = REQUIRED_FIELDS + LOCATION_FIELDS + OPTIONAL_FIELDS

#: Rows parsed per chunk: large enough that numpy conversion dominates, small enough to stream.
DEFAULT_CHUNK_ROWS = 65_536

_FLOAT_FIELDS = REQUIRED_FIELDS + ("x", "y", "lon", "lat", "occupancy")


@dataclass(eq=False)
class TrajectoryRecords:
    """Column arrays of usable samples, in file order; index i of every array is sample i.

    ``edge`` holds network edge indices (-1 only before map matching); ``x``/``y`` are NaN where
    the file gave an edge id instead of a position; ``time_headway`` is +inf where there was no
    leader; ``occupancy`` is NaN where not given; ``trip`` indexes ``trip_ids``; ``line`` is the
    1-based source line of each sample, so later stages can point back into the file.
    """

    timestamp: np.ndarray
    longitudinal_position: np.ndarray
    lateral_position: np.ndarray
    longitudinal_acceleration: np.ndarray
    lateral_acceleration: np.ndarray
    time_headway: np.ndarray
    longitudinal_speed: np.ndarray
    edge: np.ndarray
    x: np.ndarray
    y: np.ndarray
    occupancy: np.ndarray
    trip: np.ndarray
    line: np.ndarray
    trip_ids: tuple[str, ...] = ("",)

    _ARRAYS = (
        "timestamp", "longitudinal_position", "lateral_position", "longitudinal_acceleration",
        "lateral_acceleration", "time_headway", "longitudinal_speed", "edge", "x", "y", "occupancy",
        "trip", "line",
    )

    def __post_init__(self) -> None:
        dtypes = {"edge": np.int32, "trip": np.int32, "line": np.int64}
        n = None
        for name in self._ARRAYS:
            arr = np.ascontiguousarray(getattr(self, name), dtype=dtypes.get(name, np.float64))
            if arr.ndim != 1:
                raise ValueError(f"trajectory column {name} must be 1-D, got shape {arr.shape}")
            if n is None:
                n = len(arr)
            elif len(arr) != n:
                raise ValueError(f"trajectory column {name} has {len(arr)} values, expected {n}")
            setattr(self, name, arr)

    def __len__(self) -> int:
        return len(self.timestamp)

    @classmethod
    def from_columns(cls, *, trip_ids: Sequence[str] = ("",), **columns: Any) -> "TrajectoryRecords":
        """Build from keyword columns; location and optional columns default to "absent".

        The Table II columns are required. Handy for simulators and tests that already hold arrays.
        """
        missing = [f for f in REQUIRED_FIELDS if f not in columns]
        if missing:
            raise ValueError(f"from_columns needs the Table II columns; missing {missing}")
        n = len(np.asarray(columns[TIMESTAMP]))
        defaults: dict[str, Any] = {
            "edge": np.full(n, -1, np.int32),
            "x": np.full(n, np.nan),
            "y": np.full(n, np.nan),
            "occupancy": np.full(n, np.nan),
            "trip": np.zeros(n, np.int32),
            "line": np.arange(2, n + 2, dtype=np.int64),
        }
        unknown = set(columns) - set(cls._ARRAYS)
        if unknown:
            raise ValueError(f"from_columns got unknown columns {sorted(unknown)}")
        return cls(**{**defaults, **columns}, trip_ids=tuple(trip_ids))

    def take(self, index: np.ndarray) -> "TrajectoryRecords":
        """The samples at ``index`` (a boolean mask or integer indices), same trip vocabulary."""
        return TrajectoryRecords(**{n: getattr(self, n)[index] for n in self._ARRAYS}, trip_ids=self.trip_ids)

    @classmethod
    def concatenate(cls, parts: Sequence["TrajectoryRecords"]) -> "TrajectoryRecords":
        """Join parts that share one trip vocabulary (as the parser's chunks do)."""
        if not parts:
            raise ValueError("concatenate needs at least one part")
        trip_ids = max((p.trip_ids for p in parts), key=len)
        return cls(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in cls._ARRAYS}, trip_ids=trip_ids)

    def columns(self) -> dict[str, np.ndarray]:
        return {n: getattr(self, n) for n in self._ARRAYS}


#: A report lists at most this many bad rows (the first ones, by line); it counts them all.
MAX_LISTED_BAD_ROWS = 1_000


@dataclass
class ParseReport:
    """What happened to every row of a trajectory file.

    ``bad_rows`` lists the first ``MAX_LISTED_BAD_ROWS`` bad rows by line, so that a huge file of
    bad rows cannot fill the memory; ``bad_count`` counts them all."""

    path: str
    format: str  # "csv" or "jsonl"
    total_rows: int = 0
    usable_rows: int = 0
    map_matched_rows: int = 0
    bad_count: int = 0
    _listed: list[tuple[int, str]] = field(default_factory=list, repr=False)  # max-heap by line: (-line, reason)

    def add_bad(self, rows: Iterable[tuple[int, str]]) -> None:
        """Count bad rows ``(1-based line, reason)``, keeping the first ones by line for the listing."""
        for line, reason in rows:
            self.bad_count += 1
            if len(self._listed) < MAX_LISTED_BAD_ROWS:
                heapq.heappush(self._listed, (-line, reason))
            elif line < -self._listed[0][0]:
                heapq.heapreplace(self._listed, (-line, reason))

    @property
    def bad_rows(self) -> list[tuple[int, str]]:
        """The listed bad rows, ``(1-based line, reason)`` in line order."""
        return sorted((-neg, reason) for neg, reason in self._listed)

    def summary(self, max_listed: int = 5) -> str:
        """One human-readable paragraph: counts and the first few bad lines."""
        text = f"{self.path}: {self.usable_rows} usable of {self.total_rows} rows"
        if self.map_matched_rows:
            text += f" ({self.map_matched_rows} map-matched from positions)"
        if self.bad_count:
            listed = "; ".join(f"line {ln}: {why}" for ln, why in self.bad_rows[:max_listed])
            more = f"; and {self.bad_count - max_listed} more" if self.bad_count > max_listed else ""
            text += f"; {self.bad_count} bad: {listed}{more}"
        return text

    def to_dict(self) -> dict[str, object]:
        return {
            "path": self.path,
            "format": self.format,
            "total_rows": self.total_rows,
            "usable_rows": self.usable_rows,
            "map_matched_rows": self.map_matched_rows,
            "bad_count": self.bad_count,
            "bad_rows": [{"line": ln, "reason": why} for ln, why in self.bad_rows],
        }


# ---- value conversion ----------------------------------------------------------------------


def _is_missing(value: object) -> bool:
    return value is None or (isinstance(value, str) and value.strip() == "")


def to_float_column(values: Sequence[object]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Convert raw cells (str, number or None) to float64.

    Returns ``(values, missing, invalid)``: ``missing`` marks empty strings and None (JSON null
    or an absent key), ``invalid`` marks cells that are present but not numbers. Both come back as
    NaN in ``values``. The fast path is one numpy call; only a chunk that contains a bad cell pays
    for the per-cell loop.
    """
    n = len(values)
    try:
        if isinstance(values, list) and any(type(v) is bool for v in values):
            raise TypeError("JSON booleans are not numbers")
        out = np.array(values, dtype=np.float64)
    except (ValueError, TypeError):
        out = np.empty(n, dtype=np.float64)
        missing = np.zeros(n, dtype=bool)
        invalid = np.zeros(n, dtype=bool)
        for i, v in enumerate(values):
            if _is_missing(v):
                missing[i] = True
                out[i] = np.nan
            elif isinstance(v, bool):  # JSON true/false would otherwise become 1.0/0.0
                invalid[i] = True
                out[i] = np.nan
            else:
                try:
                    out[i] = float(v)  # type: ignore[arg-type]
                except (ValueError, TypeError):
                    invalid[i] = True
                    out[i] = np.nan
        return out, missing, invalid
    if out.shape != (n,):  # JSON lists inside cells broadcast into extra dimensions
        return to_float_column([v if not isinstance(v, (list, dict)) else "bad" for v in values])
    missing = np.zeros(n, dtype=bool)
    nan = np.isnan(out)
    if nan.any():  # None converts to NaN silently; tell it apart from a literal "nan"
        for i in np.flatnonzero(nan):
            missing[i] = values[i] is None
    return out, missing, np.zeros(n, dtype=bool)


# ---- the chunk parser shared by both formats --------------------------------------------------


class _ChunkParser:
    """Validates chunks of raw columns and carries the state that spans chunks."""

    def __init__(self, network: RoadNetwork) -> None:
        self.network = network
        self.last_timestamp = -math.inf
        self.trip_index: dict[str, int] = {}
        self.edge_index = network.edge_index

    def parse(self, lines: np.ndarray, raw: dict[str, Sequence[object]], bad: list[tuple[int, str]]) -> TrajectoryRecords:
        n = len(lines)
        reason: list[str | None] = [None] * n
        bad_mask = np.zeros(n, dtype=bool)

        def flag(mask: np.ndarray, make_reason) -> None:
            for i in np.flatnonzero(mask & ~bad_mask):
                reason[i] = make_reason(i)
            bad_mask[mask] = True

        cols: dict[str, np.ndarray] = {}
        for name in _FLOAT_FIELDS:
            if name not in raw:
                cols[name] = np.full(n, np.nan)
                continue
            values, missing, invalid = to_float_column(raw[name])
            cells = raw[name]
            if name == TIME_HEADWAY:
                values[missing] = np.inf  # empty / null: no leader
                flag(invalid, lambda i, c=cells: f"field {TIME_HEADWAY!r} is not a number: {c[i]!r}")
                flag(np.isnan(values), lambda i: f"field {TIME_HEADWAY!r} is NaN; leave it empty or write inf when there is no leader")
                flag(values < 0, lambda i, v=values: f"field {TIME_HEADWAY!r} is negative ({v[i]:g} s)")
            elif name in REQUIRED_FIELDS:
                flag(missing, lambda i, nm=name: f"field {nm!r} is missing")
                flag(invalid, lambda i, nm=name, c=cells: f"field {nm!r} is not a number: {c[i]!r}")
                flag(~np.isfinite(values), lambda i, nm=name, v=values: f"field {nm!r} is not finite ({v[i]})")
            else:
                flag(invalid, lambda i, nm=name, c=cells: f"field {nm!r} is not a number: {c[i]!r}")
                flag(~missing & ~invalid & ~np.isfinite(values), lambda i, nm=name, v=values: f"field {nm!r} is not finite ({v[i]})")
            cols[name] = values
        flag(cols[LONGITUDINAL_SPEED] < 0, lambda i: f"field {LONGITUDINAL_SPEED!r} is negative; speeds are magnitudes along the heading")
        occupancy = cols["occupancy"]
        flag((occupancy < 0) | (occupancy > 1), lambda i: f"field 'occupancy' is {occupancy[i]:g}; give a fraction between 0 and 1")

        edge = np.full(n, -1, dtype=np.int32)
        has_edge = np.zeros(n, dtype=bool)
        if "edge" in raw:
            names = raw["edge"]
            idx = [self.edge_index.get(v, -2) if isinstance(v, str) and v != "" else -1 for v in names]
            edge = np.array(idx, dtype=np.int32)
            has_edge = edge != -1
            unknown = edge == -2
            flag(unknown, lambda i: f"unknown edge id {names[i]!r}: not in this network ({self.network.num_edges} edges); "
                 "junction-internal edges (':...') are not roads, leave them out or give a position")
            edge[unknown] = -1
        x, y = cols["x"], cols["y"]
        lon, lat = cols["lon"], cols["lat"]
        has_xy = np.isfinite(x) & np.isfinite(y)
        has_lonlat = np.isfinite(lon) & np.isfinite(lat) & ~has_edge & ~has_xy
        if has_lonlat.any():
            outside = has_lonlat & ((np.abs(lon) > 180) | (np.abs(lat) > 90))
            flag(outside, lambda i: f"({lon[i]:g}, {lat[i]:g}) is not a valid lon/lat pair")
            convert = has_lonlat & ~outside
            if not self.network.is_georeferenced:
                flag(convert, lambda i: "lon/lat given but the network has no geo-reference; give x and y in metres")
            else:
                cx, cy = self.network.lonlat_to_xy(lon[convert], lat[convert])
                x[convert], y[convert] = cx, cy
                has_xy = has_xy | convert
        flag(~has_edge & ~has_xy, lambda i: "no location: give an edge id, or x and y, or lon and lat")

        if "trip" in raw:
            trip = np.array([self.trip_index.setdefault("" if v is None else str(v), len(self.trip_index)) for v in raw["trip"]], dtype=np.int32)
        else:
            self.trip_index.setdefault("", 0)
            trip = np.zeros(n, dtype=np.int32)

        # Time order: a row counts only when its timestamp is after every earlier usable row's.
        t = cols[TIMESTAMP]
        ok = ~bad_mask
        running = np.maximum.accumulate(np.where(ok, t, -np.inf))
        previous = np.concatenate(([self.last_timestamp], running[:-1]))
        previous = np.maximum(previous, self.last_timestamp)
        backwards = ok & (t < previous)
        repeated = ok & (t == previous)
        flag(backwards, lambda i: f"timestamp {t[i]:g} goes backwards (a previous usable row has {previous[i]:g}); "
             "timestamps must increase through the whole file")
        flag(repeated, lambda i: f"timestamp {t[i]:g} repeats the previous usable row's")
        if ok.any():
            self.last_timestamp = max(self.last_timestamp, float(running[-1]))

        for i in np.flatnonzero(bad_mask):
            bad.append((int(lines[i]), str(reason[i])))
        keep = ~bad_mask
        return TrajectoryRecords(
            timestamp=t[keep],
            longitudinal_position=cols[LONGITUDINAL_POSITION][keep],
            lateral_position=cols[LATERAL_POSITION][keep],
            longitudinal_acceleration=cols[LONGITUDINAL_ACCELERATION][keep],
            lateral_acceleration=cols[LATERAL_ACCELERATION][keep],
            time_headway=cols[TIME_HEADWAY][keep],
            longitudinal_speed=cols[LONGITUDINAL_SPEED][keep],
            edge=edge[keep],
            x=np.where(has_edge, np.nan, x)[keep],
            y=np.where(has_edge, np.nan, y)[keep],
            occupancy=occupancy[keep],
            trip=trip[keep],
            line=lines[keep],
            trip_ids=tuple(self.trip_index),
        )


# ---- file formats ---------------------------------------------------------------------------


def _open_text(path: Path) -> IO[str]:
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8-sig", newline="")
    return open(path, encoding="utf-8-sig", newline="")  # -sig: spreadsheet exports start with a BOM


def detect_format(path: str | Path) -> str:
    """``"csv"`` or ``"jsonl"``: by extension (.csv, .jsonl, .ndjson, .json, optionally .gz), else by
    the first non-blank character ("{" means JSON Lines)."""
    path = Path(path)
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    if suffixes:
        if suffixes[-1] == ".csv":
            return "csv"
        if suffixes[-1] in (".jsonl", ".ndjson", ".json"):
            return "jsonl"
    try:
        with _open_text(path) as fh:
            head = fh.read(4096).lstrip()
    except _READ_ERRORS as exc:
        raise _read_error(path, exc) from exc
    return "jsonl" if head.startswith("{") else "csv"


# What reading a damaged, non-text or non-gzip file raises: UnicodeDecodeError for bytes that are
# not UTF-8, BadGzipFile (an OSError) for a .gz that is not gzip, zlib.error for a gzip body whose
# deflate stream is broken, EOFError for a truncated one.
_READ_ERRORS = (UnicodeDecodeError, OSError, EOFError, zlib.error)


def _read_error(path: Path, exc: BaseException) -> TrajectoryError:
    if isinstance(exc, UnicodeDecodeError):
        return TrajectoryError(f"{path} is not UTF-8 text ({exc}); export it as UTF-8 CSV or JSON Lines")
    if isinstance(exc, gzip.BadGzipFile):
        return TrajectoryError(f"cannot read {path}: it is named .gz but is not gzip data ({exc}); rename it or compress it with gzip")
    if isinstance(exc, (zlib.error, EOFError)):
        return TrajectoryError(
            f"cannot read {path}: the gzip data is damaged or truncated ({type(exc).__name__}: {exc}); "
            "compress the file again, or give it uncompressed"
        )
    return TrajectoryError(f"cannot read {path}: {exc}")


def _check_columns(present: set[str], path: Path, where: str) -> None:
    missing = [f for f in REQUIRED_FIELDS if f not in present]
    if missing:
        raise TrajectoryError(
            f"{path}: {where} has no {', '.join(repr(m) for m in missing)}; every record needs the Table II fields "
            f"{', '.join(REQUIRED_FIELDS)} (see docs/trajectories.md)"
        )
    if "edge" not in present and not {"x", "y"} <= present and not {"lon", "lat"} <= present:
        raise TrajectoryError(f"{path}: {where} gives no location; add an 'edge' column, or 'x' and 'y', or 'lon' and 'lat'")


_Chunk = tuple[np.ndarray, dict[str, Sequence[object]], list[tuple[int, str]]]  # lines, raw columns, malformed rows


def _csv_chunks(fh: IO[str], path: Path, chunk_rows: int) -> Iterator[_Chunk]:
    reader = csv.reader(fh)
    # csv.Error (a field over the reader's size limit, a NUL byte, ...) is a property of the file,
    # not a bug; one try around the whole generator costs nothing per row, unlike one per next().
    try:
        yield from _csv_reader_chunks(reader, path, chunk_rows)
    except csv.Error as exc:
        hint = (
            "usually a double quote (\") that opens a field and is never closed makes the rest of the file one "
            "field: close or remove it"
            if "field larger than field limit" in str(exc)
            else "check that the file is CSV text (see docs/trajectories.md)"
        )
        raise TrajectoryError(f"{path}: CSV line {reader.line_num}: {exc}; {hint}") from exc


def _csv_reader_chunks(reader: Any, path: Path, chunk_rows: int) -> Iterator[_Chunk]:
    header: list[str] | None = None
    for row in reader:
        if row:
            header = [h.strip() for h in row]
            break
    if header is None:
        raise TrajectoryError(f"{path}: the file is empty; expected a CSV header row and one row per sample")
    header_line = reader.line_num
    present = set(header) & set(ALL_FIELDS)
    _check_columns(present, path, f"the CSV header (line {header_line})")
    positions = {name: header.index(name) for name in present}
    width = len(header)
    while True:
        rows: list[list[str]] = []
        lines: list[int] = []
        wrong: list[tuple[int, str]] = []
        for row in islice(reader, chunk_rows):
            if len(row) == width:
                rows.append(row)
                lines.append(reader.line_num)
            elif row:  # csv yields [] for blank lines, which are not records
                wrong.append((reader.line_num, f"has {len(row)} fields, the header has {width}"))
        if not rows and not wrong:
            return
        columns = list(zip(*rows)) if rows else [()] * width
        raw = {name: columns[pos] for name, pos in positions.items()}
        yield np.array(lines, dtype=np.int64), raw, wrong


def _jsonl_chunks(fh: IO[str], path: Path, chunk_rows: int) -> Iterator[_Chunk]:
    line_no = 0
    checked = False
    while True:
        objs: list[dict] = []
        lines: list[int] = []
        wrong: list[tuple[int, str]] = []
        for text in islice(fh, chunk_rows):
            line_no += 1
            if not text.strip():
                continue
            try:
                obj = json.loads(text)
            except ValueError as exc:
                wrong.append((line_no, f"not valid JSON: {exc}"))
                continue
            except RecursionError:  # json raises it, not ValueError, for arrays/objects nested too deeply
                wrong.append((line_no, "not valid JSON: nested too deeply (a record is one flat object)"))
                continue
            if not isinstance(obj, dict):
                wrong.append((line_no, f"a JSON {type(obj).__name__}, expected one object per line"))
                continue
            objs.append(obj)
            lines.append(line_no)
        if not objs and not wrong:
            return
        if objs and not checked:
            # A field that no record of the first chunk has is a format error, not a row error;
            # time_headway may be absent everywhere (no leader ever).
            seen = set().union(*(o.keys() for o in objs))
            _check_columns(seen | {TIME_HEADWAY}, path, f"no record in lines 1-{line_no}")
            checked = True
        yield np.array(lines, dtype=np.int64), _raw_from_objects(objs), wrong


def _raw_from_objects(objs: Sequence[Mapping[str, object]]) -> dict[str, Sequence[object]]:
    raw: dict[str, Sequence[object]] = {name: [o.get(name) for o in objs] for name in ALL_FIELDS}
    raw["edge"] = [v if isinstance(v, str) or v is None else str(v) for v in raw["edge"]]
    return raw


def iter_trajectory_chunks(
    path: str | Path, network: RoadNetwork, report: ParseReport | None = None, chunk_rows: int = DEFAULT_CHUNK_ROWS
) -> Iterator[TrajectoryRecords]:
    """Stream a trajectory file as validated chunks, without map matching.

    Bad rows go into ``report`` (when given) in line order. Positions stay in ``x``/``y`` with
    ``edge == -1``; :func:`read_trajectories` matches them once the whole trace is known.
    """
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f"trajectory file {path} does not exist")
    parser: _ChunkParser | None = None
    try:
        fmt = detect_format(path)
        if report is None:
            report = ParseReport(path=str(path), format=fmt)
        chunker = _csv_chunks if fmt == "csv" else _jsonl_chunks
        with _open_text(path) as fh:
            for lines, raw, wrong in chunker(fh, path, chunk_rows):
                if parser is None:
                    parser = _ChunkParser(network)
                bad: list[tuple[int, str]] = []
                chunk = parser.parse(lines, raw, bad)
                report.total_rows += len(lines) + len(wrong)
                report.add_bad(bad + wrong)
                yield chunk
    except _READ_ERRORS as exc:
        raise _read_error(path, exc) from exc


def iter_matched_blocks(
    path: str | Path,
    network: RoadNetwork,
    report: ParseReport,
    *,
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
    matcher_config: MapMatchingConfig | None = None,
    max_block_rows: int = 16 * DEFAULT_CHUNK_ROWS,
) -> Iterator[TrajectoryRecords]:
    """Stream a file as map-matched blocks, so a history of any size is read in bounded memory
    (what :func:`read_trajectories` and the profiler consume).

    A block ends where a trace does: before a new trip or after a time gap longer than the
    matcher's ``max_gap_s``, where matching and traversals restart anyway, so the blocks give what
    the whole file would. A trace longer than ``max_block_rows`` (it has no such place for a
    million rows) is cut once the block holds more: where its edge last changed, or for positions,
    which have no edge yet, at the block's end, where the matcher then restarts.
    Blocks hold usable rows only; unmatched positions go into ``report`` as bad rows, and
    ``report.usable_rows`` counts what was yielded.
    """
    from models.map_matching import MapMatchingConfig, chain_breaks

    config = matcher_config or MapMatchingConfig()
    pending: list[TrajectoryRecords] = []
    pending_rows = 0
    previous: tuple[float, int] | None = None  # (timestamp, trip) of the last row read
    for chunk in iter_trajectory_chunks(path, network, report, chunk_rows):
        if not len(chunk):
            continue
        breaks = chain_breaks(chunk.timestamp, chunk.trip, config.max_gap_s)
        # The chunk's first row starts a trace when it follows the previous chunk's last row so.
        breaks[0] = previous is not None and bool(
            chain_breaks(np.array([previous[0], chunk.timestamp[0]]), np.array([previous[1], chunk.trip[0]]), config.max_gap_s)[1])
        starts = np.flatnonzero(breaks)  # rows of the chunk that start a new trace
        previous = (float(chunk.timestamp[-1]), int(chunk.trip[-1]))
        if len(starts) and pending_rows + int(starts[-1]) > 0:
            cut = int(starts[-1])
            block = TrajectoryRecords.concatenate([*pending, chunk.take(slice(0, cut))]) if cut else TrajectoryRecords.concatenate(pending)
            yield from _usable(_match_block(block, report, network, config))
            pending, pending_rows = [chunk.take(slice(cut, None))], len(chunk) - cut
        else:
            pending.append(chunk)
            pending_rows += len(chunk)
            if pending_rows > max_block_rows:
                # A trace that long is cut where its edge last changed, so no traversal is split
                # (positions have no edge yet: they are cut here, and the matcher restarts).
                block = TrajectoryRecords.concatenate(pending)
                changes = np.flatnonzero(np.diff(block.edge) != 0)
                cut = int(changes[-1]) + 1 if len(changes) else len(block)
                yield from _usable(_match_block(block.take(slice(0, cut)), report, network, config))
                rest = block.take(np.arange(cut, len(block)))  # a copy: a view would keep the whole block alive
                pending, pending_rows = ([rest], len(rest)) if len(rest) else ([], 0)
    if pending_rows:
        yield from _usable(_match_block(TrajectoryRecords.concatenate(pending), report, network, config))


def _usable(block: TrajectoryRecords) -> Iterator[TrajectoryRecords]:
    if len(block):
        yield block


def _match_block(records: TrajectoryRecords, report: ParseReport, network: RoadNetwork, config: MapMatchingConfig) -> TrajectoryRecords:
    """Map-match the rows of ``records`` that carry positions; drop (and report) those on no road."""
    from models.map_matching import MapMatcher, chain_breaks

    needs_match = records.edge < 0
    if needs_match.any():
        sub = records.take(needs_match)
        result = MapMatcher.for_network(network, config).match(sub.x, sub.y, chain_breaks(sub.timestamp, sub.trip, config.max_gap_s))
        records.edge[needs_match] = result.edge
        unmatched = np.flatnonzero(needs_match)[result.edge < 0]
        report.add_bad((int(records.line[i]), f"position ({records.x[i]:.1f}, {records.y[i]:.1f}) is more than "
                        f"{config.search_radius_m:g} m from any road of this network") for i in unmatched)
        report.map_matched_rows += int(needs_match.sum()) - len(unmatched)
        if len(unmatched):
            records = records.take(records.edge >= 0)
    report.usable_rows += len(records)
    return records


def check_some_usable(report: ParseReport) -> None:
    """TrajectoryError when the file gave no usable row."""
    if not report.usable_rows:
        detail = f"; {report.summary()}" if report.bad_count else ""
        raise TrajectoryError(f"{report.path} has no usable rows ({report.total_rows} rows read){detail}")


def new_report(path: str | Path) -> ParseReport:
    """An empty report for ``path``, with its format when the file exists."""
    path = Path(path)
    report = ParseReport(path=str(path), format="csv")
    if path.is_file():
        report.format = detect_format(path)
    return report


def read_trajectories(
    path: str | Path,
    network: RoadNetwork,
    *,
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
    matcher_config: MapMatchingConfig | None = None,
) -> tuple[TrajectoryRecords, ParseReport]:
    """Parse a whole trajectory file, map-match its positions, and report every bad row.

    Returns the usable records (all with an edge) and the report. Raises TrajectoryError when the
    file is missing, unreadable, lacks required columns, or has no usable rows. Holds the whole
    file; the profiler streams it with :func:`iter_matched_blocks` instead.
    """
    report = new_report(path)
    parts = list(iter_matched_blocks(path, network, report, chunk_rows=chunk_rows, matcher_config=matcher_config))
    check_some_usable(report)
    return TrajectoryRecords.concatenate(parts), report


# ---- writing --------------------------------------------------------------------------------


def _float_cells(values: np.ndarray, empty_when: np.ndarray | None = None) -> list[str]:
    cells = [repr(v) for v in values.tolist()]
    if empty_when is not None:
        for i in np.flatnonzero(empty_when):
            cells[i] = ""
    return cells


def write_trajectories(
    path: str | Path, records: TrajectoryRecords, network: RoadNetwork, *, positions: bool = False, chunk_rows: int = DEFAULT_CHUNK_ROWS
) -> Path:
    """Write records as CSV or JSON Lines (by extension), atomically (temp file, fsync, then rename).

    With ``positions=False`` each row carries its edge id (records must be matched); with
    ``positions=True`` it carries ``x``/``y`` instead. ``time_headway`` +inf is written as an empty
    CSV cell or JSON null; occupancy is written only where known.
    """
    path = Path(path)
    fmt = "jsonl" if path.suffix.lower() in (".jsonl", ".ndjson", ".json") else "csv"
    if not positions and (records.edge < 0).any():
        raise ValueError("records with edge -1 cannot be written by edge id; pass positions=True")
    location = ["x", "y"] if positions else ["edge"]
    names = list(REQUIRED_FIELDS) + location + ["occupancy", "trip"]
    edge_ids = np.array(network.edge_ids, dtype=object)
    trip_ids = np.array(records.trip_ids, dtype=object)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Streamed chunk by chunk into the temp file: a driver-month would double its size in memory
    # if it were built as one string for write_atomic first.
    # Owner-only: a trajectory is a driver's movements, personal data the profile is derived from.
    with open_atomic(path, mode=0o600) as fh:
        if fmt == "csv":
            fh.write((",".join(names) + "\n").encode("utf-8"))
        for start in range(0, len(records), chunk_rows):
            part = records.take(slice(start, start + chunk_rows))
            if fmt == "csv":
                cols = [_float_cells(getattr(part, f), np.isinf(part.time_headway) if f == TIME_HEADWAY else None)
                        for f in REQUIRED_FIELDS]
                cols += [_float_cells(part.x), _float_cells(part.y)] if positions else [[_csv_cell(e) for e in edge_ids[part.edge].tolist()]]
                cols.append(_float_cells(part.occupancy, np.isnan(part.occupancy)))
                cols.append([_csv_cell(t) for t in trip_ids[part.trip].tolist()])
                fh.write(("\n".join(map(",".join, zip(*cols))) + "\n").encode("utf-8"))
            else:
                lines: list[str] = []
                for i in range(len(part)):
                    obj: dict[str, object] = {f: float(getattr(part, f)[i]) for f in REQUIRED_FIELDS}
                    if math.isinf(part.time_headway[i]):
                        obj[TIME_HEADWAY] = None
                    if positions:
                        obj["x"], obj["y"] = float(part.x[i]), float(part.y[i])
                    else:
                        obj["edge"] = edge_ids[part.edge[i]]
                    if not math.isnan(part.occupancy[i]):
                        obj["occupancy"] = float(part.occupancy[i])
                    obj["trip"] = trip_ids[part.trip[i]]
                    lines.append(json.dumps(obj) + "\n")
                fh.write("".join(lines).encode("utf-8"))
    return path


def _csv_cell(text: str) -> str:
    if any(c in text for c in ',"\n\r'):
        return '"' + text.replace('"', '""') + '"'
    return text
