"""The fleet's two Parquet tables, with fixed column types (a column that is null in every row of
one batch has the same type as in the next, so tables of many batches concatenate and query alike).

``events.parquet``: one row per braking event (:func:`brakesense.replay.events.braking_events`),
with the file, its content hash, the configuration and the vehicle. ``files.parquet``: one row per
input file.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from brakesense.replay.events import STALE_GROUP_NAMES, TRUTH_COLUMNS
from brakesense.service.codec import ERROR_KINDS
from brakesense.service.outputs import ServiceState
from brakesense.units import WHEELS

_TS = pa.timestamp("us", tz="UTC")
_STR = pa.string()
_F = pa.float64()
_I = pa.int64()


EVENT_SCHEMA = pa.schema(
    [
        ("file", _STR),
        ("file_sha256", _STR),
        ("config", _STR),
        ("vehicle", _STR),
        ("event", _I),
        ("t_start_s", _F),
        ("t_end_s", _F),
        ("wall_start", _TS),
        ("duration_s", _F),
        ("v0_kmh", _F),
        ("v_end_kmh", _F),
        ("decel_peak_mps2", _F),
        ("decel_mean_mps2", _F),
        ("mass_kg", _F),
        ("mass_source", _STR),
        ("modes", pa.list_(_STR)),
        *[(f"{n}_{w}", _F) for w in WHEELS for n in ("fx_peak_N", "fx_mean_N", "fx_valid_share")],
        ("decel_from_fx_mean_mps2", _F),
        *[(f"{n}_{w}", _F) for w in WHEELS for n in ("mu_mean", "mu_valid_share")],
        *[(c, _F) for c in TRUTH_COLUMNS],
    ]
)

FILE_SCHEMA = pa.schema(
    [
        ("file", _STR),
        ("name", _STR),
        ("file_sha256", _STR),
        ("size_bytes", _I),
        ("mtime_ns", _I),
        ("config", _STR),
        ("config_sha256", _STR),
        ("vehicle", _STR),
        ("status", _STR),
        ("error", _STR),
        ("duplicate_of", _STR),
        ("attempts", _I),
        ("damaged", pa.bool_()),
        ("wall_start", _TS),
        ("data_s", _F),
        ("wall_s", _F),
        ("realtime_factor", _F),
        ("frames_in", _I),
        ("frames_decoded", _I),
        ("frames_bad", _I),
        ("frames_out", _I),
        *[(f"bad_{k}", _I) for k in ERROR_KINDS],
        ("events", _I),
        ("status_frames", _I),
        *[(f"state_share_{s.name.lower()}", _F) for s in ServiceState],
        *[(f"stale_share_{g}", _F) for g in STALE_GROUP_NAMES],
        ("warnings", pa.list_(_STR)),
        ("problems", pa.list_(_STR)),
    ]
)


def _value(v, typ: pa.DataType):
    if v is not None and typ == _TS and isinstance(v, str):
        return dt.datetime.fromisoformat(v)
    return v


def table(rows: list[dict], schema: pa.Schema) -> pa.Table:
    """Rows as a table of ``schema`` (keys not in it are left out; missing ones are null)."""
    cols = {
        f.name: pa.array([_value(r.get(f.name), f.type) for r in rows], type=f.type) for f in schema
    }
    return pa.table(cols, schema=schema)


def write_tables(files: list[dict], events: list[dict], out_dir: Path) -> list[str]:
    """``out_dir/events.parquet`` and ``out_dir/files.parquet``; returns their paths."""
    paths = []
    for name, rows, schema in (("events", events, EVENT_SCHEMA), ("files", files, FILE_SCHEMA)):
        path = Path(out_dir) / f"{name}.parquet"
        tmp = path.with_suffix(".parquet.tmp")
        pq.write_table(table(rows, schema), tmp, compression="zstd")
        tmp.replace(path)
        paths.append(str(path))
    return paths
