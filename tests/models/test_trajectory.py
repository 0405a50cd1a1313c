"""Trajectory format: CSV / JSON Lines parsing, bad-row reports, map matching on read, writing."""

from __future__ import annotations

import gzip
import json
import math
import stat
from pathlib import Path

import numpy as np
import pytest

from models.errors import EdgerouteError, TrajectoryError
from models.network import RoadNetwork
from models.trajectory import (
    MAX_LISTED_BAD_ROWS,
    REQUIRED_FIELDS,
    ParseReport,
    TrajectoryRecords,
    detect_format,
    iter_matched_blocks,
    iter_trajectory_chunks,
    read_trajectories,
    to_float_column,
    write_trajectories,
)
from tests.networks import two_edge_network as make_network

HEADER = ",".join(REQUIRED_FIELDS) + ",edge"
@pytest.fixture(scope="module")
def net() -> RoadNetwork:
    return make_network()


def row(t: float, edge: str = "e1", headway: str = "1.8", acc: str = "0.4") -> str:
    return f"{t},{t * 10:.1f},0.1,{acc},0.05,{headway},10.0,{edge}"


def write(tmp_path: Path, name: str, lines: list[str]) -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_csv_and_jsonl_parse_to_the_same_records(tmp_path: Path, net: RoadNetwork) -> None:
    csv_lines = [HEADER + ",occupancy,trip",
                 row(0.0) + ",0.1,t1", row(0.1, headway="") + ",,t1", row(0.2, "e2", headway="inf") + ",0.5,t2"]
    objs = [
        {"timestamp": 0.0, "longitudinal_position": 0.0, "lateral_position": 0.1, "longitudinal_acceleration": 0.4,
         "lateral_acceleration": 0.05, "time_headway": 1.8, "longitudinal_speed": 10.0, "edge": "e1", "occupancy": 0.1, "trip": "t1"},
        {"timestamp": 0.1, "longitudinal_position": 1.0, "lateral_position": 0.1, "longitudinal_acceleration": 0.4,
         "lateral_acceleration": 0.05, "time_headway": None, "longitudinal_speed": 10.0, "edge": "e1", "trip": "t1"},
        {"timestamp": 0.2, "longitudinal_position": 2.0, "lateral_position": 0.1, "longitudinal_acceleration": "0.4",
         "lateral_acceleration": 0.05, "longitudinal_speed": 10.0, "edge": "e2", "occupancy": 0.5, "trip": "t2"},
    ]
    from_csv, report_csv = read_trajectories(write(tmp_path, "h.csv", csv_lines), net)
    from_jsonl, report_jsonl = read_trajectories(write(tmp_path, "h.jsonl", [json.dumps(o) for o in objs]), net)
    assert report_csv.format == "csv" and report_jsonl.format == "jsonl"
    assert report_csv.bad_rows == [] and report_jsonl.bad_rows == []
    assert report_csv.usable_rows == report_jsonl.usable_rows == 3
    for name, a in from_csv.columns().items():
        if name == "line":  # the CSV header takes line 1
            continue
        b = from_jsonl.columns()[name]
        assert np.array_equal(a, b, equal_nan=True), name
    assert from_csv.trip_ids == from_jsonl.trip_ids == ("t1", "t2")
    assert list(from_csv.time_headway) == [1.8, math.inf, math.inf]
    assert list(from_csv.edge) == [0, 0, 1]
    assert list(from_csv.line) == [2, 3, 4]
    assert from_csv.occupancy[0] == 0.1 and math.isnan(from_csv.occupancy[1])


def test_every_bad_row_is_reported_with_its_line(tmp_path: Path, net: RoadNetwork) -> None:
    lines = [
        HEADER,                       # line 1
        row(0.0),                     # 2 ok
        row(0.1, acc=""),             # 3 missing field
        row(0.2, acc="inf"),          # 4 non-finite
        row(0.3, acc="nan"),          # 5 non-finite
        row(0.4, acc="fast"),         # 6 not a number
        row(0.5),                     # 7 ok
        row(0.45),                    # 8 backwards
        row(0.5),                     # 9 repeats
        row(0.6, edge="nowhere"),     # 10 unknown edge
        row(0.7, edge=":J1_0"),       # 11 junction-internal edge
        "0.8,8,0.1,0.4",              # 12 wrong field count
        "",                           # 13 blank: not a record
        row(0.9, headway="-1"),       # 14 negative headway
        row(1.0, headway="nan"),      # 15 NaN headway
        row(1.1, edge=""),            # 16 no location
        row(1.2),                     # 17 ok
    ]
    records, report = read_trajectories(write(tmp_path, "bad.csv", lines), net)
    assert list(records.line) == [2, 7, 17]
    assert report.usable_rows == 3 and report.total_rows == 15
    bad = dict(report.bad_rows)
    assert sorted(bad) == [3, 4, 5, 6, 8, 9, 10, 11, 12, 14, 15, 16]
    assert "'longitudinal_acceleration' is missing" in bad[3]
    assert "not finite" in bad[4] and "not finite" in bad[5]
    assert "not a number: 'fast'" in bad[6]
    assert "goes backwards" in bad[8] and "0.45" in bad[8]
    assert "repeats" in bad[9]
    assert "unknown edge id 'nowhere'" in bad[10]
    assert "':J1_0'" in bad[11]
    assert "has 4 fields, the header has 8" in bad[12]
    assert "negative" in bad[14]
    assert "NaN" in bad[15]
    assert "no location" in bad[16]
    assert "line 3:" in report.summary()
    assert report.to_dict()["bad_count"] == 12


def test_jsonl_bad_rows(tmp_path: Path, net: RoadNetwork) -> None:
    good = {"timestamp": 1.0, "longitudinal_position": 0.0, "lateral_position": 0.0, "longitudinal_acceleration": 0.1,
            "lateral_acceleration": 0.0, "time_headway": 2.0, "longitudinal_speed": 5.0, "edge": "e1"}
    missing = {k: v for k, v in good.items() if k != "longitudinal_speed"} | {"timestamp": 2.0}
    lines = [json.dumps(good), "{not json", json.dumps([1, 2]), json.dumps(missing),
             json.dumps(good | {"timestamp": 3.0, "lateral_acceleration": True}),
             json.dumps(good | {"timestamp": 0.5}), json.dumps(good | {"timestamp": 4.0, "edge": "zz"}),
             json.dumps(good | {"timestamp": 5.0})]
    records, report = read_trajectories(write(tmp_path, "bad.jsonl", lines), net)
    assert list(records.line) == [1, 8]
    bad = dict(report.bad_rows)
    assert sorted(bad) == [2, 3, 4, 5, 6, 7]
    assert "not valid JSON" in bad[2]
    assert "expected one object per line" in bad[3]
    assert "'longitudinal_speed' is missing" in bad[4]
    assert "'lateral_acceleration' is not a number" in bad[5]
    assert "goes backwards" in bad[6]
    assert "unknown edge id 'zz'" in bad[7]


def test_timestamps_are_checked_across_chunks(tmp_path: Path, net: RoadNetwork) -> None:
    lines = [HEADER] + [row(t / 10) for t in range(10)] + [row(0.35)] + [row(t / 10) for t in range(10, 14)]
    records, report = read_trajectories(write(tmp_path, "chunks.csv", lines), net, chunk_rows=4)
    assert report.bad_rows[0][0] == 12 and "goes backwards" in report.bad_rows[0][1]
    assert len(records) == 14


def test_empty_file_is_an_error(tmp_path: Path, net: RoadNetwork) -> None:
    with pytest.raises(TrajectoryError, match="empty"):
        read_trajectories(write(tmp_path, "empty.csv", [""]), net)


def test_header_only_has_no_usable_rows(tmp_path: Path, net: RoadNetwork) -> None:
    with pytest.raises(TrajectoryError, match=r"no usable rows \(0 rows read\)"):
        read_trajectories(write(tmp_path, "header.csv", [HEADER]), net)


def test_no_usable_rows_lists_the_bad_lines(tmp_path: Path, net: RoadNetwork) -> None:
    path = write(tmp_path, "allbad.csv", [HEADER, row(0.0, edge="x"), row(0.1, acc="")])
    with pytest.raises(TrajectoryError) as info:
        read_trajectories(path, net)
    message = str(info.value)
    assert "no usable rows (2 rows read)" in message and "line 2:" in message and "line 3:" in message
    assert isinstance(info.value, EdgerouteError)


def test_missing_columns_and_missing_location_are_format_errors(tmp_path: Path, net: RoadNetwork) -> None:
    no_headway = ",".join(f for f in REQUIRED_FIELDS if f != "time_headway") + ",edge"
    with pytest.raises(TrajectoryError, match="'time_headway'"):
        read_trajectories(write(tmp_path, "cols.csv", [no_headway, "0,0,0,0,0,0,e1"]), net)
    with pytest.raises(TrajectoryError, match="no location"):
        read_trajectories(write(tmp_path, "loc.csv", [",".join(REQUIRED_FIELDS), "0,0,0,0,0,1,0"]), net)
    with pytest.raises(TrajectoryError, match="does not exist"):
        read_trajectories(tmp_path / "absent.csv", net)


def test_positions_are_map_matched_on_read(tmp_path: Path, net: RoadNetwork) -> None:
    header = ",".join(REQUIRED_FIELDS) + ",x,y"
    lines = [header] + [f"{i / 10},{i},0,0,0,,10,{190.5 + i},1.0" for i in range(20)]
    lines.append("2.0,20,0,0,0,,10,300,900")  # far off the map
    records, report = read_trajectories(write(tmp_path, "xy.csv", lines), net)
    assert report.map_matched_rows == 20
    assert list(records.edge) == [0] * 10 + [1] * 10  # crosses J1 at x = 200
    assert report.bad_rows == [(22, "position (300.0, 900.0) is more than 30 m from any road of this network")]


def test_lonlat_needs_a_georeferenced_network_and_matches(tmp_path: Path) -> None:
    geo = make_network(georeferenced=True)
    lon, lat = geo.xy_to_lonlat(np.array([50.0, 60.0, 70.0]), np.array([1.0, 1.0, 1.0]))
    header = ",".join(REQUIRED_FIELDS) + ",lon,lat"
    lines = [header] + [f"{i},{i},0,0,0,,10,{lo!r},{la!r}" for i, (lo, la) in enumerate(zip(lon.tolist(), lat.tolist()))]
    path = write(tmp_path, "ll.csv", lines)
    records, _ = read_trajectories(path, geo)
    assert list(records.edge) == [0, 0, 0]
    assert records.x == pytest.approx([50.0, 60.0, 70.0], abs=1e-6)
    with pytest.raises(TrajectoryError) as info:
        read_trajectories(path, make_network())
    assert "no geo-reference" in str(info.value)


def test_write_then_read_round_trips_csv_jsonl_and_gzip(tmp_path: Path, net: RoadNetwork) -> None:
    n = 50
    records = TrajectoryRecords.from_columns(
        timestamp=np.arange(n) * 0.1, longitudinal_position=np.arange(n) * 1.0, lateral_position=np.full(n, 0.2),
        longitudinal_acceleration=np.linspace(-3, 3, n), lateral_acceleration=np.linspace(0, 1, n),
        time_headway=np.where(np.arange(n) % 7 == 0, np.inf, 1.5), longitudinal_speed=np.full(n, 9.5),
        edge=np.where(np.arange(n) < 25, 0, 1), occupancy=np.where(np.arange(n) % 3 == 0, np.nan, 0.25),
        trip=np.where(np.arange(n) < 30, 0, 1), trip_ids=("morning", "evening"),
    )
    for name in ("out.csv", "out.jsonl"):
        back, report = read_trajectories(write_trajectories(tmp_path / name, records, net), net)
        assert report.bad_rows == []
        for col in ("timestamp", "longitudinal_acceleration", "time_headway", "edge", "occupancy", "trip"):
            assert np.array_equal(getattr(back, col), getattr(records, col), equal_nan=True), (name, col)
        assert back.trip_ids == ("morning", "evening")
    plain = write_trajectories(tmp_path / "copy.csv", records, net)
    gz = tmp_path / "copy.csv.gz"
    gz.write_bytes(gzip.compress(plain.read_bytes()))
    back, _ = read_trajectories(gz, net)
    assert np.array_equal(back.timestamp, records.timestamp)
    assert not list(tmp_path.glob("*.tmp"))


def test_written_files_are_readable_by_others_and_a_failed_write_leaves_nothing(tmp_path: Path, net: RoadNetwork) -> None:
    records = TrajectoryRecords.from_columns(**{f: np.zeros(3) for f in REQUIRED_FIELDS}, edge=np.zeros(3))
    path = write_trajectories(tmp_path / "driver.csv", records, net)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600  # a driver's movements: readable by the owner only
    before = path.read_bytes()
    bad = TrajectoryRecords.from_columns(**{f: np.zeros(3) for f in REQUIRED_FIELDS}, edge=np.array([0, 0, 7]))
    with pytest.raises(IndexError):  # edge 7 does not exist: fails half-way through writing the rows
        write_trajectories(path, bad, net)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["driver.csv"]


def test_detect_format_by_content(tmp_path: Path) -> None:
    path = tmp_path / "history.txt"
    path.write_text('\n{"timestamp": 0}\n')
    assert detect_format(path) == "jsonl"
    path.write_text(HEADER + "\n")
    assert detect_format(path) == "csv"


# ---- files that cannot be read: always a TrajectoryError, never a bare library exception ----------


def _corrupt_gzip(text: str) -> bytes:
    raw = bytearray(gzip.compress(text.encode("utf-8")))
    raw[10:26] = b"\xff" * 16  # right after the 10-byte gzip header: an invalid deflate block type
    return bytes(raw)


def test_an_unclosed_quote_that_swallows_the_file_is_a_trajectory_error(tmp_path: Path, net: RoadNetwork) -> None:
    # The quote opens a field that never closes, so every later line joins it until the csv
    # module's 131072-character field limit raises _csv.Error.
    lines = [HEADER, row(0.0), row(0.1, edge='"e1')] + [row(0.2 + t / 10) for t in range(5000)]
    with pytest.raises(TrajectoryError, match=r"quote.csv: CSV line \d+: field larger than field limit .*double quote"):
        read_trajectories(write(tmp_path, "quote.csv", lines), net)


@pytest.mark.parametrize("name", ["damaged.csv.gz", "damaged.gz"])  # by extension, and sniffed by detect_format
def test_a_damaged_gzip_body_is_a_trajectory_error(tmp_path: Path, net: RoadNetwork, name: str) -> None:
    path = tmp_path / name
    path.write_bytes(_corrupt_gzip("\n".join([HEADER, row(0.0), row(0.1)]) + "\n"))
    with pytest.raises(TrajectoryError, match=rf"cannot read .*{name}: the gzip data is damaged or truncated \(error: .*\); compress"):
        read_trajectories(path, net)


def test_a_file_named_gz_that_is_not_gzip_is_a_trajectory_error(tmp_path: Path, net: RoadNetwork) -> None:
    path = write(tmp_path, "history.gz", [HEADER, row(0.0)])  # detect_format has to open it to sniff
    with pytest.raises(TrajectoryError, match=r"history.gz: it is named .gz but is not gzip data"):
        detect_format(path)
    with pytest.raises(TrajectoryError, match=r"history.gz: it is named .gz but is not gzip data"):
        read_trajectories(path, net)


def test_a_file_that_is_not_utf8_is_a_trajectory_error_even_while_sniffing(tmp_path: Path, net: RoadNetwork) -> None:
    path = tmp_path / "history.txt"
    path.write_bytes(HEADER.encode() + b"\n0,0,0,0,0,1.8,10,\xe9\xff\n")
    with pytest.raises(TrajectoryError, match=r"history.txt is not UTF-8 text .*export it as UTF-8"):
        read_trajectories(path, net)
    with pytest.raises(TrajectoryError, match="is not UTF-8 text"):
        list(iter_trajectory_chunks(path, net))


def test_json_nested_too_deeply_is_a_bad_row_not_a_crash(tmp_path: Path, net: RoadNetwork) -> None:
    good = json.dumps({f: 0.0 for f in REQUIRED_FIELDS} | {"edge": "e1"})
    path = write(tmp_path, "deep.jsonl", [good, "[" * 100_000 + "]" * 100_000])
    records, report = read_trajectories(path, net)
    assert len(records) == 1
    assert report.bad_rows == [(2, "not valid JSON: nested too deeply (a record is one flat object)")]


def test_to_float_column_tells_missing_from_invalid() -> None:
    values, missing, invalid = to_float_column(["1.5", "", None, "x", "nan", 2])
    assert list(missing) == [False, True, True, False, False, False]
    assert list(invalid) == [False, False, False, True, False, False]
    assert values[0] == 1.5 and values[5] == 2.0 and math.isnan(values[4])


def test_csv_with_a_byte_order_mark(tmp_path: Path, net: RoadNetwork) -> None:
    path = tmp_path / "excel.csv"
    path.write_bytes(("\ufeff" + HEADER + "\n" + row(0.0) + "\n").encode("utf-8"))
    records, report = read_trajectories(path, net)
    assert len(records) == 1 and report.bad_rows == []


@pytest.mark.parametrize("chunk_rows", [15, 16])  # 15: a trip starts on a chunk's first row
def test_positions_match_the_same_in_small_chunks(tmp_path: Path, net: RoadNetwork, chunk_rows: int) -> None:
    # Blocks end where trips end, so a trip read across many chunks matches as it does whole.
    header = ",".join(REQUIRED_FIELDS) + ",x,y,trip"
    lines = [header] + [f"{i / 10},{i},0,0,0,,10,{5.0 + 8.5 * (i % 45)},{1.0 + (i % 3) * 0.5},t{i // 45}" for i in range(200)]
    path = write(tmp_path, "xy.csv", lines)
    whole, _ = read_trajectories(path, net)
    chunked, report = read_trajectories(path, net, chunk_rows=chunk_rows)
    assert report.usable_rows == len(whole) == 200
    for col in ("edge", "timestamp", "trip", "line"):
        assert np.array_equal(getattr(chunked, col), getattr(whole, col)), col


def test_a_trace_longer_than_a_block_is_cut_where_its_edge_changes(tmp_path: Path, net: RoadNetwork) -> None:
    # One trip of 100 rows with a 10 s gap after row 45: a block ends at the gap (where matching
    # and traversals restart anyway). The 55 rows after it, on e1 then e2 from row 70, hold no
    # such place: once more than 50 are pending the block is cut where the edge changed, so the
    # traversal on e2 is never split.
    times = [i / 10 + (10.0 if i >= 45 else 0.0) for i in range(100)]
    path = write(tmp_path, "long.csv", [HEADER] + [row(t, "e1" if i < 70 else "e2") for i, t in enumerate(times)])
    report = ParseReport(path=str(path), format="csv")
    blocks = list(iter_matched_blocks(path, net, report, chunk_rows=10, max_block_rows=50))
    assert [len(b) for b in blocks] == [45, 25, 30] and report.usable_rows == 100
    assert np.array_equal(np.concatenate([b.line for b in blocks]), np.arange(2, 102))
    assert [set(b.edge.tolist()) for b in blocks[1:]] == [{0}, {1}]


def test_a_report_lists_the_first_bad_rows_and_counts_them_all() -> None:
    report = ParseReport(path="x.csv", format="csv")
    report.add_bad((line, "bad") for line in range(MAX_LISTED_BAD_ROWS + 500, 1, -1))
    assert report.bad_count == MAX_LISTED_BAD_ROWS + 499
    assert [line for line, _ in report.bad_rows] == list(range(2, MAX_LISTED_BAD_ROWS + 2))
    assert report.to_dict()["bad_count"] == MAX_LISTED_BAD_ROWS + 499
