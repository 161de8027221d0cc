"""A fleet's logs replayed as Ray tasks: one task per file, each exactly ``brakesense replay``'s
pipeline (:func:`~brakesense.replay.job.replay_file`), results gathered into two Parquet tables by
the driver.

* Ray: no address starts a local instance sized to this machine (``--workers``: how many CPUs it
  gets); ``auto`` joins the cluster this node belongs to (``ray start --head`` / ``ray start
  --address``); ``ray://HOST:PORT`` connects through Ray Client (a KubeRay head service, for
  instance).
* Each finished file is written at once as a part (``OUT/parts/<file sha>-<path sha>-<config
  sha>.json``), so an interrupted batch loses only the files in flight. A rerun with the same
  configuration skips every file whose part is there: by path, size and modification time without
  reading it, else by the sha256 of its content (computed in the task, so a renamed or moved copy is
  still found done). The configuration's hash covers everything that changes an estimate: its
  settings, the bytes of the DBC, model and tire map it uses (the shipped ones where it names none),
  brakesense's sources on the replay path and its libraries' versions; each task checks that its
  node has the same (else the batch stops: one line).
* A task that raises, or whose worker dies, is retried once; then the file is recorded as ``failed``
  with the error, and the batch goes on. A file that gives nothing to estimate from (``replay``'s
  verdict) is recorded as ``no_data`` with the reason and not retried (it would say the same again).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import json
import logging
import math
import os
import socket
import time
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from urllib.parse import urlsplit

from brakesense.errors import ConfigError
from brakesense.estimation import DEFAULT_MODEL_PATH
from brakesense.estimation.tire_map import DEFAULT_MAP_PATH
from brakesense.replay.events import wall_time
from brakesense.replay.job import ReplayOptions, replay_file
from brakesense.service.config import load_config
from brakesense.vehicle import file_sha256

log = logging.getLogger("brakesense.fleet")

PART_DIR = "parts"
PER_FILE_DIR = "files"
PROGRESS_EVERY_S = 10.0
CONNECT_TIMEOUT_S = 5.0
# input frames dropped as bad (error/remote frames apart)
BAD_FRAME_KINDS = (
    "dlc",
    "fd",
    "range",
    "nan",
    "e2e",
)
_CONFIG_IGNORED = {
    "source",
    "interface",
    "channel",
    "interface_named",
    "channel_named",
    "bus_kwargs",
    "record",
}


@dataclass(frozen=True)
class FleetOptions:
    out_dir: Path
    config: str = "c_class_can"
    ray_address: str | None = None  # None: a local instance; "auto"; "HOST:PORT"; "ray://HOST:PORT"
    # local: CPUs given to Ray; a cluster: tasks in flight (default: its CPUs)
    workers: int | None = None
    per_file: bool = False  # also write replay's MCAP and CSV per file under OUT/files/
    progress: bool = True


@dataclass
class FleetResult:
    files: list[dict] = field(default_factory=list)  # one row per input file (the per-file table)
    events: list[dict] = field(default_factory=list)  # one row per braking event (the events table)
    skipped: int = 0  # files found done by an earlier run
    replayed: int = 0
    wall_s: float = 0.0
    ray_start_s: float = 0.0
    outputs: list[str] = field(default_factory=list)

    @property
    def failed(self) -> list[dict]:
        return [f for f in self.files if f["status"] != "ok"]


# --- the task (runs on a Ray worker)
# -------------------------------------------------------------------------


class NodeMismatch(RuntimeError):
    """A worker runs other code or files than the driver: no file of the batch can be replayed
    comparably."""


def replay_task(
    path: str, config: str, config_sha: str, done: frozenset, per_file_dir: str | None
) -> dict:
    """Hash one file, and unless ``done`` holds its hash, replay it as ``brakesense replay`` does;
    returns the part: the file's row and its events."""
    here = config_sha256(config)
    # another brakesense, configuration, DBC or model on this node than on the driver
    if here != config_sha:
        raise NodeMismatch(
            "a node's brakesense, libraries or configuration files differ from the driver's (hash "
            f"{here[:12]} there, {config_sha[:12]} on the driver): install the same brakesense on "
            "every node, give the same files at the same paths, and run the command outside a "
            "checkout that shadows the installed package"
        )
    st = os.stat(path)
    sha = file_sha256(path)
    ident = {
        "file": path,
        "file_sha256": sha,
        "size_bytes": st.st_size,
        "mtime_ns": st.st_mtime_ns,
        "config": config,
        "config_sha256": config_sha,
    }
    if sha in done:
        return {"file": {**ident, "status": "done"}, "events": []}
    out_dir = (
        str(Path(per_file_dir) / f"{sha[:16]}_{Path(path).name.replace('.', '_')}")
        if per_file_dir
        else None
    )
    opts = ReplayOptions(
        config=config,
        out_dir=out_dir,
        mcap=out_dir is not None,
        csv=out_dir is not None,
        events=True,
    )
    s = replay_file(path, opts)

    cfg = load_config(config)
    errs = s.diagnostics.get("frame_errors", {})
    row = {
        **ident,
        "name": Path(path).name,
        "vehicle": cfg.vehicle.name,
        "status": "no_data" if s.error else "ok",
        "error": s.error,
        "attempts": 1,
        "damaged": s.damaged,
        "data_s": s.data_s,
        "wall_s": s.wall_s,
        "realtime_factor": s.realtime_factor,
        "frames_in": s.frames_in,
        "frames_decoded": s.diagnostics.get("frames_decoded", 0),
        "frames_bad": sum(int(errs.get(k, 0)) for k in BAD_FRAME_KINDS),
        "frames_out": s.frames_out,
        **{f"bad_{k}": int(v) for k, v in errs.items()},
        "events": len(s.events),
        "warnings": s.warnings,
        "problems": s.problems,
        "wall_start": None,
        **s.status,
    }

    if s.t_first_us is not None:
        row["wall_start"] = _iso(wall_time(s.t_first_us))
    common = {"file": path, "file_sha256": sha, "config": config, "vehicle": cfg.vehicle.name}
    events = [
        {**common, **{k: _iso(v) if k == "wall_start" else v for k, v in e.items()}}
        for e in s.events
    ]
    return {"file": row, "events": events}


def _iso(t) -> str | None:
    return None if t is None else t.isoformat()


# --- the driver
# ---------------------------------------------------------------------------------------------


def config_sha256(config: str) -> str:
    """The hash of everything that changes an estimate (module doc): the configuration's settings,
    the bytes of the DBC, the friction model and the tire map it uses (the shipped ones where it
    names none), the code on the replay path and the versions of the libraries it runs on (so a
    changed estimator is never taken for done). Not cached: a file edited between two batches in one
    process changes it."""
    cfg = load_config(config)
    doc = {k: v for k, v in _canonical(cfg).items() if k not in _CONFIG_IGNORED}
    doc["friction_model"] = _canonical(cfg.friction_model or DEFAULT_MODEL_PATH)
    doc["tire_map"] = _canonical(cfg.tire_map or DEFAULT_MAP_PATH)
    doc["code"] = _code_sha256()
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


# what a replay runs (not the CLI, training, the simulator or this package); tests/test_fleet.py
# holds it to what brakesense.replay.job imports
_REPLAY_PATH = (
    "estimation",
    "service",
    "io",
    "replay",
    "evaluation/metrics.py",
    "units.py",
    "errors.py",
    "progress.py",
    "vehicle.py",
    "tire.py",
    "sprung_body.py",
    "filekind.py",
    "_core_build.py",
)
_LIBRARIES = ("numpy", "onnxruntime", "cantools", "python-can", "mcap")


@functools.lru_cache(maxsize=1)
def _code_sha256() -> str:
    """The sources on the replay path (as installed here) and the libraries' versions, in a stable
    order."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for part in _REPLAY_PATH:
        top = root / part
        for p in sorted(top.rglob("*.py")) if top.is_dir() else [top]:
            if p.is_file():  # (not an editor's dangling lock link)
                h.update(str(p.relative_to(root)).encode())
                h.update(p.read_bytes())
    for lib in _LIBRARIES:
        try:
            h.update(f"{lib}=={version(lib)}".encode())
        except PackageNotFoundError:
            h.update(f"{lib} missing".encode())
    return h.hexdigest()


def _canonical(x):
    """A configuration as JSON: files by the sha256 of their bytes (a copy elsewhere is the same
    input)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _canonical(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, Path):
        return f"sha256:{file_sha256(x)}" if x.is_file() else str(x)
    if isinstance(x, enum.Enum):
        return x.value
    if isinstance(x, dict):
        return {str(k): _canonical(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set, frozenset)):
        items = [_canonical(v) for v in x]
        return sorted(items, key=json.dumps) if isinstance(x, (set, frozenset)) else items
    if hasattr(x, "tolist"):  # numpy
        return x.tolist()
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def run_fleet(files: list[Path], options: FleetOptions) -> FleetResult:
    """Replay ``files`` as Ray tasks (module doc); writes ``OUT/events.parquet`` and
    ``OUT/files.parquet``."""
    import ray

    from brakesense.fleet.tables import write_tables  # pyarrow (fleet extra)

    out = Path(options.out_dir)
    parts_dir = out / PART_DIR
    parts_dir.mkdir(parents=True, exist_ok=True)
    # a bad configuration is one clear error before Ray starts
    cfg_sha = config_sha256(options.config)
    earlier = _load_parts(parts_dir, cfg_sha)
    by_stat = {
        (p["file"]["file"], p["file"]["size_bytes"], p["file"]["mtime_ns"]): p for p in earlier
    }
    # by content: a copy or a moved file is done too
    parts = {p["file"]["file_sha256"]: p for p in earlier}
    result = FleetResult()
    todo: list[Path] = []
    chosen: dict[str, dict] = {}  # input path -> its part
    for f in files:
        try:
            st = f.stat()
        except OSError as exc:  # gone since it was listed: recorded, the batch goes on
            chosen[str(f)] = _failed(
                f, options.config, cfg_sha, f"cannot read it ({exc.strerror or exc})", 0
            )
            log.warning("%s: cannot read it (%s)", f, exc.strerror or exc)
            continue
        part = by_stat.get((str(f), st.st_size, st.st_mtime_ns))
        if part is not None:
            chosen[str(f)] = part
            result.skipped += 1
        else:
            todo.append(f)
    t0 = time.perf_counter()
    if todo:
        result.ray_start_s = _start_ray(options)
        try:
            _run_tasks(ray, todo, options, cfg_sha, parts, chosen, result)
        finally:
            ray.shutdown()
    result.wall_s = round(time.perf_counter() - t0, 3)
    rows = _counted_once([chosen[str(f)] for f in files if str(f) in chosen])
    result.files = [p["file"] for p in rows]
    result.events = [e for p in rows for e in p["events"]]
    result.outputs = write_tables(result.files, result.events, out)
    return result


def _run_tasks(
    ray,
    todo: list[Path],
    options: FleetOptions,
    cfg_sha: str,
    parts: dict,
    chosen: dict,
    result: FleetResult,
) -> None:
    """Every file of ``todo`` through a task, at most ``workers`` in flight, the largest first (the
    batch ends sooner when the long files do not come last); each result written as a part when it
    arrives."""
    task = ray.remote(num_cpus=1, max_retries=0)(replay_task)
    done_ref = ray.put(frozenset(p["file"]["file_sha256"] for p in parts.values()))
    per_file = str(Path(options.out_dir) / PER_FILE_DIR) if options.per_file else None
    # --workers bounds the files in flight; without it a window of several times the cluster's CPUs
    # keeps Ray (and an autoscaler) seeing more demand than there are cores, without every task spec
    # held at once
    cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
    width = options.workers or max(256, 4 * cpus)
    sizes = {f: _size(f) for f in todo}
    queue = sorted(todo, key=sizes.__getitem__)  # largest last: popped first
    progress = _Progress(sizes, options.progress)
    pending: dict = {}

    def submit(path: Path, attempt: int) -> None:
        pending[task.remote(str(path), options.config, cfg_sha, done_ref, per_file)] = (
            path,
            attempt,
        )

    while queue or pending:
        while queue and len(pending) < width:
            submit(queue.pop(), 1)
        ready, rest = ray.wait(list(pending), num_returns=1, timeout=PROGRESS_EVERY_S)
        if ready and rest:  # everything else that is done too, without waiting
            ready += ray.wait(rest, num_returns=len(rest), timeout=0)[0]
        for ref in ready:
            path, attempt = pending.pop(ref)
            try:
                part = ray.get(ref)
            except ray.exceptions.RayError as exc:
                # the same for every file: stop
                if isinstance(getattr(exc, "cause", None), NodeMismatch):
                    raise ConfigError(str(exc.cause)) from exc
                if attempt == 1:
                    log.warning("%s: %s; retrying once", path.name, _reason(exc))
                    submit(path, 2)
                    continue
                part = _failed(path, options.config, cfg_sha, _reason(exc))
            if part["file"]["status"] == "done":  # the same content, done before under another name
                part = _renamed(parts[part["file"]["file_sha256"]], part["file"])
                result.skipped += 1
            else:
                part["file"]["attempts"] = attempt
                parts.setdefault(part["file"]["file_sha256"], part)
                result.replayed += 1
            _write_part(Path(options.out_dir) / PART_DIR, part)
            chosen[str(path)] = part
            progress.done(path, part["file"])
        progress.line()
    progress.close()


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:  # gone meanwhile: its task says so
        return 0


def _renamed(part: dict, ident: dict) -> dict:
    """An earlier file's part for a copy of it: the copy's path, size and time, the same results."""
    keys = ("file", "size_bytes", "mtime_ns")
    row = {**part["file"], **{k: ident[k] for k in keys}, "name": Path(ident["file"]).name}
    return {"file": row, "events": [{**e, "file": ident["file"]} for e in part["events"]]}


def _counted_once(rows: list[dict]) -> list[dict]:
    """The batch's parts with each content's brakings once: the first file of a content (in input
    order) keeps its events; a later copy in the same batch keeps its row, naming that file in
    ``duplicate_of``."""
    first: dict[str, str] = {}
    out = []
    for part in rows:
        f = part["file"]
        sha = f.get("file_sha256")
        if sha is None or f["status"] == "failed":
            out.append(part)
        elif sha not in first:
            first[sha] = f["file"]
            out.append({"file": {**f, "duplicate_of": None}, "events": part["events"]})
        else:
            out.append({"file": {**f, "duplicate_of": first[sha], "events": 0}, "events": []})
    return out


def _reason(exc: BaseException) -> str:
    """One line: the task's own exception where there is one (not Ray's traceback around it)."""
    import ray

    if isinstance(exc, ray.exceptions.RayTaskError) and exc.cause is not None:
        cause = exc.cause
        text = str(cause).strip()
        return f"{type(cause).__name__}: {text.splitlines()[0] if text else ''}"
    if isinstance(exc, ray.exceptions.WorkerCrashedError):
        return "its worker process died (out of memory, or a crash in native code)"
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def _failed(path: Path, config: str, cfg_sha: str, error: str, attempts: int = 2) -> dict:
    """The part of a file that gave an error instead of a result (no content hash: it may not be
    readable)."""
    size: int | None = None
    mtime: int | None = None
    try:
        st = path.stat()
        size, mtime = st.st_size, st.st_mtime_ns
    except OSError:
        pass
    return {
        "file": {
            "file": str(path),
            "file_sha256": None,
            "size_bytes": size,
            "mtime_ns": mtime,
            "config": config,
            "config_sha256": cfg_sha,
            "name": path.name,
            "status": "failed",
            "error": error,
            "attempts": attempts,
            "events": 0,
        },
        "events": [],
    }


def _part_path(parts_dir: Path, part: dict) -> Path:
    f = part["file"]
    where = hashlib.sha256(f["file"].encode()).hexdigest()[:8]  # copies of one file: one part each
    return parts_dir / f"{f['file_sha256'][:16]}-{where}-{f['config_sha256'][:12]}.json"


def _write_part(parts_dir: Path, part: dict) -> None:
    if part["file"]["status"] == "failed":  # a rerun tries it again: nothing to skip it by
        return
    path = _part_path(parts_dir, part)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(part, default=str))
    os.replace(tmp, path)  # a part is there whole or not at all (a batch killed mid-write)


def _load_parts(parts_dir: Path, cfg_sha: str) -> list[dict]:
    """The parts of earlier runs with this configuration (an unreadable part: its file is
    redone)."""
    out: list[dict] = []
    for p in sorted(parts_dir.glob(f"*-{cfg_sha[:12]}.json")):
        try:
            part = json.loads(p.read_text())
            ok = part["file"].get("config_sha256") == cfg_sha
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            log.warning("%s: unreadable (%s); its file is replayed again", p, exc)
            continue
        if ok:
            out.append(part)
    return out


def _start_ray(options: FleetOptions) -> float:
    """Start or join Ray; returns the seconds it took. An address nobody answers at: one line
    (ConfigError)."""
    import ray

    t0 = time.perf_counter()
    address = options.ray_address
    if address is None:
        if options.workers is not None and options.workers < 1:
            raise ConfigError("--workers must be >= 1")
        # errors only: its notices on cluster security (token authentication) concern clusters, not
        # this instance
        try:
            ray.init(
                address="local",
                num_cpus=options.workers or os.cpu_count() or 1,
                include_dashboard=False,
                log_to_driver=False,
                logging_level=logging.ERROR,
            )
        except Exception as exc:  # Ray raises plain Exceptions for start-up failures
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ConfigError(
                f"cannot start a local Ray instance ({first}); check free ports and space in "
                f"/tmp (RAY_TMPDIR), or join a running one with --ray"
            ) from exc
        return time.perf_counter() - t0
    if address != "auto":
        _check_reachable(address)
    try:
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    except Exception as exc:  # Ray raises plain Exceptions for connection failures
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(
            f"--ray {address}: cannot join the Ray cluster ({first}); start one with `ray start "
            "--head` or check the address"
        ) from exc
    return time.perf_counter() - t0


def _check_reachable(address: str) -> None:
    """HOST:PORT or ray://HOST:PORT answers on TCP within CONNECT_TIMEOUT_S (Ray itself waits
    minutes)."""
    parts = urlsplit(address if "://" in address else f"gcs://{address}")
    try:
        port = parts.port
    except ValueError:  # not a number, or beyond 65535
        port = None
    if parts.scheme not in ("ray", "gcs") or not parts.hostname or port is None:
        raise ConfigError(
            f"--ray {address}: not a Ray address; use auto, HOST:PORT (the head's GCS port, "
            "6379 by default) or ray://HOST:PORT (Ray Client, 10001 by default)"
        )
    try:
        with socket.create_connection((parts.hostname, port), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise ConfigError(
            f"--ray {address}: nothing answers there ({exc.strerror or exc}); start the cluster "
            "with `ray start --head` or check the address and port"
        ) from exc


class _Progress:
    """Files and hours of data done, the rate and the time left (by bytes), one line every
    PROGRESS_EVERY_S."""

    def __init__(self, sizes: dict[Path, int], enabled: bool) -> None:
        self.enabled = enabled
        self.total = len(sizes)
        self.bytes_total = sum(sizes.values()) or 1
        self.n = self.bytes = 0
        self.data_s = 0.0
        self.t0 = self.last = time.monotonic()

    def done(self, path: Path, row: dict) -> None:
        self.n += 1
        self.bytes += row.get("size_bytes") or 0
        self.data_s += row.get("data_s") or 0.0
        if row["status"] != "ok" and self.enabled:
            log.warning("%s: %s: %s", path.name, row["status"], row.get("error"))

    def line(self, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (not force and now - self.last < PROGRESS_EVERY_S):
            return
        self.last = now
        wall = now - self.t0
        left = wall * (self.bytes_total - self.bytes) / self.bytes if self.bytes else math.nan
        log.info(
            "fleet: %d/%d files, %.2f h of data in %.0f s (%.0fx real time), about %s left",
            self.n,
            self.total,
            self.data_s / 3600,
            wall,
            self.data_s / wall if wall > 0 else 0.0,
            f"{left:.0f} s" if math.isfinite(left) else "?",
        )

    def close(self) -> None:
        self.line(force=True)
