"""Reading and validating the JSON tables of a nuScenes version folder, before anything uses them.

:func:`read_tables` parses every table file (a file that is missing, unreadable, not JSON or not a
list of objects is a problem naming that file). :func:`validate_tables` then checks, against
:mod:`unim2ae.data.table_schema`: required fields and their types, finite poses and calibrations,
unit quaternions, unique tokens, every foreign key resolvable, ``prev`` chains going back in time,
one key-frame row per required channel of each sample, camera intrinsics and image sizes, and the
map rows the devkit needs. Every problem is collected (none stops the others) and each is blamed on
the row that holds the bad value, never on what it would break later: a NaN ego pose is one problem
against ``ego_pose.json``; the sensor files that use it are not examined. Dangling ``prev``/``next``
links (a subset of a larger release) are notes, not problems: :func:`cut_dangling_links` ends those
chains before indexing.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from unim2ae.data.errors import TableProblem
from unim2ae.data.table_schema import LINKS, REFS, SCHEMA, TABLES

Tables = dict[str, list[dict]]


@dataclass(frozen=True)
class TableReport:
    """What :func:`validate_tables` found.

    Attributes:
        problems: every problem, in table order (empty: the tables are sound).
        dangling: ``(table, field) -> count`` of links to rows that are not in the tables.
    """

    problems: tuple[TableProblem, ...]
    dangling: dict[tuple[str, str], int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def notes(self) -> list[str]:
        """One line per dangling-link kind (what a subset dataroot looks like)."""
        out = []
        for (table, name), n in sorted(self.dangling.items()):
            target = LINKS[(table, name)]
            out.append(
                f"{n} {table} row(s) have a '{name}' link to a {target} row that is not in the tables "
                "(a subset dataroot): the chain ends there"
            )
        return out


def _row_id(row: dict, i: int) -> str:
    t = row.get("token")
    return t if isinstance(t, str) and t else f"#{i}"


# ---- reading ---------------------------------------------------------------------------------
def read_table(path: Path, name: str) -> tuple[list[dict] | None, list[TableProblem]]:
    """``(rows, problems)`` of one table file; ``rows`` is ``None`` when the file cannot be used.

    Rows that are not JSON objects are problems and left out of ``rows``.
    """

    def whole(message: str) -> tuple[None, list[TableProblem]]:
        return None, [TableProblem(str(path), name, None, None, message)]

    if not path.is_file():
        return whole("table file not found")
    try:
        raw = path.read_bytes()
    except OSError as e:
        return whole(f"cannot read the table file: {e.strerror or e}")
    try:
        data = json.loads(raw)
    except UnicodeDecodeError as e:
        return whole(f"the table file is not UTF-8 text: {e}")
    except json.JSONDecodeError as e:
        return whole(f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}")
    except RecursionError:
        return whole("invalid JSON: nested too deeply")
    if not isinstance(data, list):
        return whole(f"the table is a JSON {type(data).__name__}, not a list of rows")
    rows, problems = [], []
    for i, row in enumerate(data):
        if isinstance(row, dict):
            rows.append(row)
        else:
            why = f"row is a {type(row).__name__}, not an object"
            problems.append(TableProblem(str(path), name, f"#{i}", None, why))
    return rows, problems


def read_tables(version_dir: str | Path) -> tuple[Tables, list[TableProblem]]:
    """Every table of :data:`TABLES` that could be read, and the problems of those that could not."""
    version_dir = Path(version_dir)
    tables, problems = {}, []
    for name in TABLES:
        rows, found = read_table(version_dir / f"{name}.json", name)
        problems.extend(found)
        if rows is not None:
            tables[name] = rows
    return tables, problems


# ---- validation --------------------------------------------------------------------------------
def _schema_problems(path: str, name: str, rows: list[dict]) -> tuple[list[TableProblem], dict[str, int]]:
    """Field problems of one table and its ``token -> row index`` map (first occurrence wins)."""
    problems, index = [], {}
    checks = SCHEMA[name]
    for i, row in enumerate(rows):
        rid = _row_id(row, i)
        for key, check in checks.items():
            if key not in row:
                problems.append(TableProblem(path, name, rid, key, "required field is missing"))
            elif (why := check(row[key])) is not None:
                problems.append(TableProblem(path, name, rid, key, why))
        t = row.get("token")
        if isinstance(t, str) and t:
            if t in index:
                problems.append(TableProblem(path, name, t, "token", f"token is not unique (also row #{index[t]})"))
            else:
                index[t] = i
    return problems, index


def _tokens_usable(rows: list[dict]) -> bool:
    return all(isinstance(r.get("token"), str) and r["token"] for r in rows)


def _key(value):
    """``value`` when it can be a token (a string), else ``None``: a list or object in a token field is that
    field's own problem, and must not break the cross-row lookups (sets and dicts need hashable keys)."""
    return value if isinstance(value, str) else None


def _ok(row: dict, key: str, name: str) -> bool:
    """The field is present and of its schema type (so cross-row checks do not repeat field problems)."""
    return key in row and SCHEMA[name][key](row[key]) is None


def validate_tables(
    tables: Tables,
    version_dir: str | Path,
    dataroot: str | Path | None = None,
    required_channels: tuple[str, ...] = (),
    camera_channels: tuple[str, ...] = (),
    incomplete: frozenset[str] = frozenset(),
) -> TableReport:
    """Every problem of the parsed tables (see the module docstring).

    Args:
        tables: table name -> rows, as :func:`read_tables` returns (a missing table is skipped: its
            own problem was reported when reading, and nothing is blamed for referring to it).
        version_dir: the folder the problems name files in.
        dataroot: where ``map.filename`` must exist (not checked when ``None``).
        required_channels: channels every sample needs one key-frame ``sample_data`` row of.
        camera_channels: channels whose key frames need a positive image size.
        incomplete: tables that lost rows while reading (rows that are not objects): references
            into them are not blamed (the lost row is the problem).
    """
    version_dir = Path(version_dir)

    def where(name: str) -> str:
        return str(version_dir / f"{name}.json")

    problems: list[TableProblem] = []
    index: dict[str, dict[str, int]] = {}
    for name in TABLES:
        if name in tables:
            found, index[name] = _schema_problems(where(name), name, tables[name])
            problems.extend(found)

    # a table with a row whose token is unusable cannot tell a dangling reference from one to that row:
    # the broken token is the problem, references into the table are not blamed for it
    complete = {
        name for name in index
        if name not in incomplete and (len(index[name]) == len(tables[name]) or _tokens_usable(tables[name]))
    }
    for (name, key), target in REFS.items():
        if name not in tables or target not in complete:
            continue
        for i, row in enumerate(tables[name]):
            if _ok(row, key, name) and row[key] not in index[target]:
                problems.append(
                    TableProblem(where(name), name, _row_id(row, i), key, f"{row[key]} is not in {target}.json")
                )

    dangling: Counter = Counter()
    for (name, key), target in LINKS.items():
        if name not in tables or target not in complete:
            continue
        for row in tables[name]:
            if _ok(row, key, name) and row[key] and row[key] not in index[target]:
                dangling[(name, key)] += 1

    problems.extend(_chain_time_problems(tables, index, where("sample_data")))
    problems.extend(_sensor_problems(tables, index, where, required_channels, camera_channels))
    problems.extend(_map_problems(tables, where("map"), dataroot))
    return TableReport(tuple(problems), dict(dangling))


def check_tables(
    version_dir: str | Path,
    dataroot: str | Path | None = None,
    required_channels: tuple[str, ...] = (),
    camera_channels: tuple[str, ...] = (),
) -> tuple[Tables, TableReport]:
    """:func:`read_tables` then :func:`validate_tables`: ``(tables, report)`` with every problem of both."""
    tables, read_problems = read_tables(version_dir)
    incomplete = frozenset(p.table for p in read_problems if p.token is not None)
    report = validate_tables(tables, version_dir, dataroot, required_channels, camera_channels, incomplete)
    return tables, TableReport((*read_problems, *report.problems), report.dangling)


def _chain_time_problems(tables: Tables, index: dict, path: str) -> list[TableProblem]:
    """A ``sample_data`` row earlier than the row its ``prev`` names (its sweep lag would be negative)."""
    if "sample_data" not in tables:
        return []
    rows, out = tables["sample_data"], []
    for i, row in enumerate(rows):
        if not (_ok(row, "prev", "sample_data") and _ok(row, "timestamp", "sample_data")) or not row["prev"]:
            continue
        j = index["sample_data"].get(row["prev"])
        if j is None or not _ok(rows[j], "timestamp", "sample_data"):
            continue
        if row["timestamp"] < rows[j]["timestamp"]:
            out.append(
                TableProblem(path, "sample_data", _row_id(row, i), "timestamp",
                             f"{row['timestamp']} is earlier than its prev row {row['prev']} ({rows[j]['timestamp']})")
            )
    return out


def _sensor_problems(tables: Tables, index: dict, where, required: tuple[str, ...], cameras: tuple[str, ...]):
    """Camera intrinsics and image sizes; one key-frame row per required channel of each sample."""
    out: list[TableProblem] = []
    if not {"sensor", "calibrated_sensor"} <= tables.keys():
        return out
    sensors, calibs = tables["sensor"], tables["calibrated_sensor"]

    def channel_of_calib(cs_token) -> str | None:
        j = index["calibrated_sensor"].get(_key(cs_token))
        if j is None or not _ok(calibs[j], "sensor_token", "calibrated_sensor"):
            return None
        k = index["sensor"].get(calibs[j]["sensor_token"])
        return sensors[k]["channel"] if k is not None and _ok(sensors[k], "channel", "sensor") else None

    present = {s["channel"] for s in sensors if _ok(s, "channel", "sensor")}
    for channel in required:
        if channel not in present and _tokens_usable(sensors) and all(_ok(s, "channel", "sensor") for s in sensors):
            out.append(TableProblem(where("sensor"), "sensor", None, "channel", f"no sensor row has channel {channel}"))
    required = tuple(c for c in required if c in present)

    camera_sensors = {
        s["token"] for s in sensors if _ok(s, "token", "sensor") and s.get("modality") == "camera"
    }
    for i, cs in enumerate(calibs):
        if _key(cs.get("sensor_token")) in camera_sensors and _ok(cs, "camera_intrinsic", "calibrated_sensor"):
            k = cs["camera_intrinsic"]
            if k == [] or not (k[0][0] > 0 and k[1][1] > 0):
                out.append(TableProblem(where("calibrated_sensor"), "calibrated_sensor", _row_id(cs, i),
                                        "camera_intrinsic", f"{k!r} of a camera has no positive focal lengths"))

    if "sample_data" not in tables:
        return out
    keyframes: dict[str, Counter] = {}
    orphans = False
    unknown = set()  # samples with a row of unknown key-frame status or channel: already a problem of that row
    for i, sd in enumerate(tables["sample_data"]):
        if not _ok(sd, "is_key_frame", "sample_data"):
            unknown.add(_key(sd.get("sample_token")))
            continue
        if not sd["is_key_frame"]:
            continue
        channel = channel_of_calib(sd.get("calibrated_sensor_token"))
        if channel is None:
            unknown.add(_key(sd.get("sample_token")))
            continue
        if index["sample_data"].get(_key(sd.get("token")), i) != i:
            continue  # a duplicated row: its own problem, not a second key frame
        if channel in cameras:
            for key in ("width", "height"):
                if _ok(sd, key, "sample_data") and sd[key] <= 0:
                    out.append(TableProblem(where("sample_data"), "sample_data", _row_id(sd, i), key,
                                            f"{sd[key]} is not a positive image size of the {channel} key frame"))
        if _ok(sd, "sample_token", "sample_data") and sd["sample_token"] in index.get("sample", {}):
            keyframes.setdefault(sd["sample_token"], Counter())[channel] += 1
        else:
            orphans = True  # a key frame of an unknown sample: that row is the problem

    if orphans:
        return out

    for s in tables.get("sample", []):
        if not _ok(s, "token", "sample") or s["token"] in unknown:
            continue
        have = keyframes.get(s["token"], Counter())
        for channel in required:
            if have[channel] != 1:
                what = "no" if have[channel] == 0 else f"{have[channel]}"
                out.append(TableProblem(where("sample_data"), "sample_data", None, None,
                                        f"sample {s['token']} has {what} key-frame {channel} row(s), needs one"))
    return out


def _map_problems(tables: Tables, path: str, dataroot: str | Path | None) -> list[TableProblem]:
    """The devkit needs a non-empty map table whose ``log_tokens`` cover every log, and each map file."""
    if "map" not in tables:
        return []
    maps = tables["map"]
    if not maps:
        return [TableProblem(path, "map", None, None, "the map table is empty (the devkit needs one row per map)")]
    out, covered = [], set()
    for i, m in enumerate(maps):
        if _ok(m, "log_tokens", "map"):
            covered.update(m["log_tokens"])
        if dataroot is not None and _ok(m, "filename", "map") and not (Path(dataroot) / m["filename"]).is_file():
            out.append(TableProblem(path, "map", _row_id(m, i), "filename", f"map file {m['filename']} not found"))
    for log in tables.get("log", []):
        t = log.get("token")
        if isinstance(t, str) and t and t not in covered:
            out.append(TableProblem(path, "map", None, "log_tokens", f"no map row lists log {t}"))
    return out


def cut_dangling_links(tables: Tables) -> Tables:
    """The tables with every dangling ``prev``/``next``-style link set to ``""`` (chains end there).

    Rows that change are copies; the input is not modified. Call on tables that passed validation.
    """
    tokens = {name: {r.get("token") for r in rows} for name, rows in tables.items()}
    out = dict(tables)
    for name in {n for n, _ in LINKS}:
        if name not in tables:
            continue
        keys = [(k, t) for (n, k), t in LINKS.items() if n == name]
        new_rows, changed = [], False
        for row in tables[name]:
            cut = {k: "" for k, t in keys if isinstance(row.get(k), str) and row[k] and row[k] not in tokens.get(t, ())}
            if cut:
                row, changed = {**row, **cut}, True
            new_rows.append(row)
        if changed:
            out[name] = new_rows
    return out
