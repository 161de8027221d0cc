"""brakesense fleet: logs replayed as tasks on a real local Ray instance (no mock of Ray), the
events and files tables, damaged files, resumed batches, failing tasks retried once, unreachable
clusters; and the braking-event derivation itself (no Ray)."""

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray")
pq = pytest.importorskip("pyarrow.parquet")

from simcache import simulated

from brakesense.replay.events import MERGE_GAP_S, Samples, braking_events, events_from_recording
from brakesense.replay.job import ReplayOptions, replay_file
from brakesense.service.outputs import DecodedOutput
from brakesense.sim.io import write_mcap
from brakesense.sim.traffic import write_traffic


def _stop(speed_kph, mass, mu, seed):
    return {
        "duration_s": 6.0,
        "stop_after_halt_s": 1.5,
        "initial_speed_kph": speed_kph,
        "mass_kg": mass,
        "driver": [
            {"t_s": 0.0, "action": "speed", "target_kph": speed_kph},
            {"t_s": 0.5, "action": "brake", "pressure_bar": 150.0, "ramp_s": 0.15},
        ],
        "road": {"mu": mu},
        "sensors": {"noise": True, "seed": seed},
    }


GOOD = ("truth.mcap", "plain.log")


def _fleet(*args, timeout=240):
    r = subprocess.run(
        [sys.executable, "-m", "brakesense.cli", "fleet", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return r.returncode, r.stdout, r.stderr


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet_logs")
    write_mcap([simulated(_stop(60.0, 1850.0, 0.7, 4))], d / "truth.mcap")
    write_traffic([simulated(_stop(80.0, 1700.0, 0.4, 5))], d / "plain.log")
    (d / "sub").mkdir()
    # found in a sub-folder; nothing readable
    (d / "sub" / "noise.log").write_bytes(bytes(range(256)) * 400)
    text = (d / "plain.log").read_text()
    # damaged: cut off, the first half replays
    (d / "sub" / "cut.log").write_text(text[: len(text) // 2])
    return d


@pytest.fixture(scope="module")
def batch(logs, tmp_path_factory):
    out = tmp_path_factory.mktemp("fleet_out")
    rc, stdout, stderr = _fleet(logs, "--out", out, "--workers", "2", "--json")
    return out, rc, json.loads(stdout), stderr


def _rows(path: Path) -> list[dict]:
    return pq.read_table(path).to_pylist()


def test_a_batch_with_a_damaged_file_records_it_and_replays_the_rest(batch, logs):
    out, rc, printed, stderr = batch
    files = {Path(r["file"]).name: r for r in _rows(out / "files.parquet")}
    assert rc == 1, stderr  # one file gave nothing: said, and the exit status says it too
    assert set(files) == {"truth.mcap", "plain.log", "noise.log", "cut.log"}
    assert (
        files["noise.log"]["status"] == "no_data" and "no CAN frames" in files["noise.log"]["error"]
    )
    assert (
        files["cut.log"]["status"] == "ok"
        and files["cut.log"]["damaged"]
        and files["cut.log"]["events"] == 1
    )
    for name in GOOD:
        f = files[name]
        assert f["status"] == "ok" and not f["damaged"] and f["attempts"] == 1 and f["events"] == 1
        assert (
            f["frames_decoded"] > 2000 and f["frames_bad"] == 0 and f["state_share_running"] == 1.0
        )
        assert (
            f["stale_share_wheels"] == 0.0
            and 4.5 < f["data_s"] < 6.5
            and len(f["file_sha256"]) == 64
        )
    assert "1 of 4 files gave no estimates" in stderr and "noise.log: no_data" in stderr
    assert {Path(r["file"]).name for r in printed} == set(files)


def test_the_events_table_equals_the_events_of_per_file_replays(batch, logs, tmp_path):
    """Each file replayed alone as `brakesense replay` does, its events derived from the MCAP it
    wrote: the same rows as the fleet's table, value for value."""
    out = batch[0]
    table = _rows(out / "events.parquet")
    for name in GOOD:
        src = logs / name
        replay_file(str(src), ReplayOptions(out_dir=str(tmp_path / name)))
        mine = events_from_recording(tmp_path / name / f"{src.stem}.replay.mcap", source=src)
        theirs = [
            {k: v for k, v in r.items() if k not in ("file", "file_sha256", "config", "vehicle")}
            for r in table
            if Path(r["file"]).name == name
        ]
        assert mine == theirs and len(mine) == 1
    truth = next(r for r in table if r["file"].endswith("truth.mcap"))
    assert truth["truth_mass_kg"] == 1850.0 and truth["mass_source"] == "measured"
    assert abs(truth["mass_kg"] - 1850.0) < 20 and abs(truth["v0_kmh"] - 60.0) < 1.5
    assert 0.6 < truth["mu_mean_FL"] < 0.8 and truth["truth_mu_mean_FL"] == pytest.approx(0.7)
    assert 0.85 < truth["fx_peak_N_FL"] / truth["truth_fx_peak_N_FL"] < 1.1
    plain = next(r for r in table if r["file"].endswith("plain.log"))
    # no truth, no wall clock in the log
    assert plain["truth_mass_kg"] is None and plain["wall_start"] is None
    assert "BRAKE_ESTIMATING" in plain["modes"] and plain["decel_peak_mps2"] > 3.0


def test_the_readme_query_runs_on_the_table(batch):
    duckdb = pytest.importorskip("duckdb")
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    query = readme.split("<!-- fleet-query -->")[1].split("```sql")[1].split("```")[0]
    rows = duckdb.sql(query.replace("fleet-out/", f"{batch[0]}/")).fetchall()
    assert len(rows) == 4 * 3  # per wheel, per file with events (cut.log, plain.log, truth.mcap)


def test_a_rerun_skips_what_is_done_and_replays_only_what_is_new(batch, logs, tmp_path):
    """Same logs again: nothing replayed (by path, size and time); a copy under a new name: found
    done by its content; two files of one content in a batch: the brakings counted once (the later
    names the first in duplicate_of); a file whose part was lost: replayed."""
    out0 = batch[0]
    out = tmp_path / "out"
    shutil.copytree(out0, out)
    before = _rows(out / "events.parquet")
    t = time.perf_counter()
    rc, _stdout, stderr = _fleet(logs, "--out", out)
    assert rc == 1 and "0 replayed, 4 done before" in stderr and "Ray start 0.0 s" in stderr, stderr
    assert time.perf_counter() - t < 60
    assert _rows(out / "events.parquet") == before
    logs2 = tmp_path / "logs"
    shutil.copytree(logs, logs2)
    shutil.copy(logs2 / "plain.log", logs2 / "copy_of_plain.log")
    for part in (out / "parts").glob("*.json"):
        if json.loads(part.read_text())["file"]["file"].endswith("truth.mcap"):
            part.unlink()
    rc, _stdout, stderr = _fleet(
        logs2 / "truth.mcap", logs2 / "copy_of_plain.log", logs2 / "plain.log", "--out", out
    )
    # both plain.log copies by content
    assert rc == 0 and "1 replayed, 2 done before" in stderr, stderr
    files = {r["name"]: r for r in _rows(out / "files.parquet")}
    assert (
        files["copy_of_plain.log"]["duplicate_of"] is None
        and files["copy_of_plain.log"]["events"] == 1
    )
    assert (
        files["plain.log"]["duplicate_of"] == str(logs2 / "copy_of_plain.log")
        and files["plain.log"]["events"] == 0
    )
    events = {Path(r["file"]).name: r for r in _rows(out / "events.parquet")}
    # one content, one braking: counted once
    assert set(events) == {
        "truth.mcap",
        "copy_of_plain.log",
    }
    plain = next(r for r in before if r["file"].endswith("plain.log"))
    assert {**events["copy_of_plain.log"], "file": None} == {**plain, "file": None}


def test_a_failing_task_is_retried_once_then_recorded_and_the_batch_finishes(logs, tmp_path):
    """Per-file outputs on storage that cannot take them (a file where their folder must be): every
    task raises; each is tried twice, recorded as failed with its error, and the tables are still
    written."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "files").write_text("not a folder")
    rc, _stdout, stderr = _fleet(
        logs / "truth.mcap", logs / "plain.log", "--out", out, "--per-file"
    )
    assert rc == 1 and "retrying once" in stderr, stderr
    files = _rows(out / "files.parquet")
    assert [r["status"] for r in files] == ["failed", "failed"] and all(
        r["attempts"] == 2 for r in files
    )
    assert all(
        ("FileExistsError" in r["error"] or "NotADirectoryError" in r["error"]) for r in files
    )
    assert _rows(out / "events.parquet") == [] and not list((out / "parts").glob("*.json"))


@pytest.mark.parametrize(
    "address, fragment",
    [
        ("127.0.0.1:1", "nothing answers there"),
        ("ray://127.0.0.1:1", "nothing answers there"),
        ("head.example.invalid", "not a Ray address"),
    ],
)
def test_a_cluster_that_cannot_be_reached_is_one_line_and_exit_2(logs, tmp_path, address, fragment):
    t = time.perf_counter()
    rc, stdout, stderr = _fleet(logs / "plain.log", "--out", tmp_path, "--ray", address)
    assert rc == 2 and fragment in stderr and len(stderr.strip().splitlines()) == 1, stderr
    assert time.perf_counter() - t < 30


def test_bad_inputs_are_one_line_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "x.txt").write_text("x")
    for args, fragment in (
        (["nothing_here.log"], "no such file"),
        ([tmp_path / "empty"], "no log files"),
        ([tmp_path / "x.txt"], "unknown log format"),
        ([f"{tmp_path}/*.mcap"], "matches no log"),
    ):
        rc, _o, stderr = _fleet(*args, "--out", tmp_path / "o")
        assert rc == 2 and fragment in stderr and len(stderr.strip().splitlines()) == 1, stderr


# --- the event derivation, without Ray
# ----------------------------------------------------------------------


def _frames(t_ms, active, v0_kmh=50.0, mass=1700.0, valid=True):
    out = []
    for t, a in zip(t_ms, active, strict=True):
        vals = {
            "BrakeActive": a,
            "Mode": 5 if a else 2,
            "Mass": mass,
            "MassValid": int(valid),
            "MassNominal": int(not valid),
            "V0": v0_kmh if a else float("nan"),
        }
        out.append(DecodedOutput(int(t * 1000), "BS_Mass", 928, vals, True, True))
        fx = {
            **{f"Fx_{w}": -2000.0 for w in ("FL", "FR", "RL", "RR")},
            **{f"FxValid_{w}": 1 for w in ("FL", "FR", "RL", "RR")},
        }
        out.append(DecodedOutput(int(t * 1000), "BS_BrakeForce", 930, fx, True, True))
    return out


def test_a_short_brake_light_dropout_does_not_split_a_stop_and_a_long_pause_does():
    t = np.arange(0, 3000, 10)
    active = (
        ((t >= 500) & (t < 1500))
        | ((t >= 1500 + 1000 * MERGE_GAP_S / 2) & (t < 2000))
        | (t >= 2600)
    )
    s = Samples(t.astype(np.int64) * 1000, np.full(len(t), 10.0), np.full(len(t), -6.0))
    ev = braking_events(_frames(t, active.astype(int)), s)
    assert [(e["t_start_s"], e["t_end_s"]) for e in ev] == [(0.5, 1.99), (2.6, 2.99)]
    e = ev[0]
    assert e["decel_mean_mps2"] == 6.0 and e["fx_peak_N_FL"] == 2000.0 and e["v0_kmh"] == 50.0
    assert e["decel_from_fx_mean_mps2"] == pytest.approx(4 * 2000.0 / 1700.0, abs=1e-3)
    assert e["mass_source"] == "measured" and e["truth_mass_kg"] is None
    assert e["modes"] == ["BRAKE_ESTIMATING", "DRIVING"]  # the dropout's mode is in the event too


def test_an_epoch_stamped_log_gives_the_wall_time_and_a_nominal_mass_says_so():
    t0 = 1_733_000_000_000  # ms: 2024-11-30
    t = t0 + np.arange(0, 1000, 10)
    s = Samples(t.astype(np.int64) * 1000, np.full(len(t), 10.0), np.full(len(t), -3.0))
    (ev,) = braking_events(_frames(t, (t >= t0 + 200).astype(int), valid=False), s)
    assert (
        ev["wall_start"].isoformat() == "2024-11-30T20:53:20.200000+00:00"
        and ev["mass_source"] == "nominal"
    )


def test_a_file_gone_since_it_was_listed_is_recorded_without_starting_ray(tmp_path):
    from brakesense.fleet.batch import FleetOptions, run_fleet

    r = run_fleet([tmp_path / "gone.log"], FleetOptions(out_dir=tmp_path / "out", progress=False))
    (row,) = _rows(tmp_path / "out" / "files.parquet")
    assert row["status"] == "failed" and "No such file" in row["error"] and row["attempts"] == 0
    assert r.ray_start_s == 0.0 and r.failed == [r.files[0]]


def test_the_fleet_code_hash_covers_every_module_a_replay_imports():
    """A changed reader, scorer or estimator must not let a rerun reuse old parts."""
    import grimp

    from brakesense.fleet.batch import _REPLAY_PATH

    g = grimp.build_graph("brakesense")
    used = g.find_upstream_modules("brakesense.replay.job") | {"brakesense.replay.job"}

    def covered(module: str) -> bool:
        rel = module.removeprefix("brakesense.").replace(".", "/")
        return any(
            rel == p.removesuffix(".py") or rel.startswith(p + "/") or rel == p
            for p in _REPLAY_PATH
        )

    missing = sorted(m for m in used if m != "brakesense" and not covered(m))
    assert not missing, missing
