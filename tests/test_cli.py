"""The command line: commands exist, user errors are one line with exit code 2, outputs are
written."""

import subprocess
import sys

import numpy as np
import pytest

from brakesense.cli import main
from brakesense.estimation.tire_map import TireMap
from brakesense.sim.io import read_csv


def test_help_lists_commands(capsys):
    try:
        main(["--help"])
    except SystemExit as exc:
        assert exc.code == 0
    out = capsys.readouterr().out
    for cmd in ("simulate", "tire-map", "vehicle-calibrate"):
        assert cmd in out


def test_simulate_writes_csv_and_plot(tmp_path):
    scen = tmp_path / "s.toml"
    scen.write_text(
        'duration_s = 1.0\ninitial_speed_kph = 50.0\n[[driver]]\nt_s = 0.0\naction = "speed"\n'
        'target_kph = 50.0\n[[driver]]\nt_s = 0.2\naction = "brake"\npressure_bar = 80.0\n'
    )
    assert (
        main(
            [
                "simulate",
                str(scen),
                "--out",
                str(tmp_path / "r.csv"),
                "--plot",
                str(tmp_path / "r.png"),
                "--quiet",
            ]
        )
        == 0
    )
    runs = read_csv(tmp_path / "r.csv")
    assert len(runs) == 1 and runs[0]["omega_radps"].shape == (1001, 4)
    assert runs[0]["true_fx_N"][-1].max() < -500.0  # braking by the end
    assert (tmp_path / "r.png").stat().st_size > 10_000


def test_user_errors_are_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("duration_s = 1.0\nroad = { mu = 7.0 }\n")
    for args in (
        ["simulate", str(bad)],
        ["simulate", "no_such_scenario"],
        ["tire-map", "--fz", "5000", "--out", str(tmp_path / "m.npz")],
        ["simulate", "fig13_mu_transition_1800kg", "--out", str(tmp_path / "x.txt")],
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "brakesense.cli", *args], capture_output=True, text=True
        )
        assert proc.returncode == 2, args
        assert "Traceback" not in proc.stderr
        assert proc.stderr.strip().count("\n") == 0 and "error:" in proc.stderr


def test_tire_map_command_rebuilds_the_shipped_map(tmp_path):
    """`brakesense tire-map` rebuilds the shipped map from the tire file. The grid is the same to
    the bit; the forces to 1e-12 relative, not to the bit: the Magic Formula's transcendental
    functions come from numpy, whose last digit may differ between releases (numpy 2.4.6 moves 3 of
    942 values by 2e-16 relative)."""
    out = tmp_path / "map.npz"
    assert main(["tire-map", "--out", str(out)]) == 0
    built, shipped = TireMap.load(out), TireMap.load()
    np.testing.assert_array_equal(built.fz, shipped.fz)
    np.testing.assert_array_equal(built.slip, shipped.slip)
    np.testing.assert_allclose(built.fx0, shipped.fx0, rtol=1e-12, atol=0.0)


def test_the_daemon_never_imports_training_or_plotting_libraries():
    code = (
        "import sys\nfrom brakesense.cli import main\n"
        "main(['serve', '--interface', 'virtual', '--channel', 'no-torch', '--duration', '0.3'])\n"
        "bad = [m for m in ('torch', 'onnx', 'matplotlib') if m in sys.modules]\n"
        "assert not bad, bad\nprint('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr


def test_version_and_verbose_after_the_command(capsys):
    import pytest

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("brakesense ")
    from brakesense.cli import _lazy_parser

    for argv in (
        ["-v", "vehicle-calibrate"],
        ["vehicle-calibrate", "-v"],
        ["vehicle-calibrate", "--verbose"],
    ):
        assert _lazy_parser(argv).parse_args(argv).verbose is True, argv
    assert _lazy_parser(["vehicle-calibrate"]).parse_args(["vehicle-calibrate"]).verbose is False


def test_simulate_with_nothing_to_do_or_into_a_missing_folder_is_one_line(tmp_path, capsys):
    assert main(["simulate", "fig13_mu_transition_1800kg"]) == 2
    assert "nothing to do" in capsys.readouterr().err
    missing = tmp_path / "no" / "such" / "run.csv"
    assert main(["simulate", "fig13_mu_transition_1800kg", "--out", str(missing)]) == 2
    assert "does not exist" in capsys.readouterr().err and not (tmp_path / "no").exists()


def test_replay_csv_keeps_the_microseconds_of_epoch_stamped_logs(tmp_path):
    import csv

    scen = tmp_path / "s.toml"
    scen.write_text('duration_s = 1.0\n[[driver]]\nt_s = 0.0\naction = "coast"\n')
    rel = tmp_path / "rel.log"
    assert main(["simulate", str(scen), "--out", str(rel), "--quiet"]) == 0
    epoch = tmp_path / "epoch.log"
    lines = []
    for line in rel.read_text().splitlines():
        t, rest = line[1:].split(")", 1)
        lines.append(f"({1733050000.0 + float(t):.6f}){rest}")
    epoch.write_text("\n".join(lines) + "\n")
    assert main(["replay", str(epoch), "--out", str(tmp_path / "out")]) == 0
    with (tmp_path / "out" / "epoch.estimates.csv").open() as fh:
        t = [float(r["t_s"]) for r in csv.DictReader(fh)]
    assert len(t) > 50 and len(set(t)) == len(t)  # one row per output instant, each its own time
    assert 0.009 < min(b - a for a, b in zip(t, t[1:])) and t[0] > 1.7e9


def test_progress_is_a_bar_only_on_a_terminal_and_plain_lines_in_a_log(monkeypatch, caplog):
    import logging

    from brakesense import progress

    monkeypatch.setattr(progress, "LINE_EVERY_S", 0.0)
    caplog.set_level(logging.INFO, logger="brakesense.progress")
    b = progress.bar(total=4, desc="simulate", unit="step")  # pytest's stderr is not a terminal
    assert isinstance(b, progress._Lines)
    for _ in range(4):
        b.update(1)
    b.close()
    lines = [r.getMessage() for r in caplog.records]
    assert any("simulate: 2/4 step (50 %)" in m for m in lines) and any(
        "done, 4 step" in m for m in lines
    )
    assert all("\r" not in m for m in lines)
    assert list(progress.bar(range(3), enabled=False)) == [0, 1, 2]


def test_simulate_into_a_redirected_log_writes_no_bar(tmp_path):
    import subprocess
    import sys

    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "brakesense.cli",
            "simulate",
            "fig12_mass_1780",
            "--out",
            str(tmp_path / "x.csv"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr and "it/s" not in r.stderr and "step/s" not in r.stderr


def test_every_command_help_has_examples_and_shows_defaults(capsys):
    from brakesense.cli import COMMANDS, main

    for name in COMMANDS:
        with pytest.raises(SystemExit):
            main([name, "--help"])
        out = capsys.readouterr().out
        assert "examples:\n  brakesense " + name in out, name
    with pytest.raises(SystemExit):
        main(["replay", "--help"])
    # --config's default, said
    assert "(default: c_class_can)" in " ".join(capsys.readouterr().out.split())


# every optional extra's packages (pyproject's [project.optional-dependencies]), as a plain
# `pip install brakesense` lacks them
EXTRA_PACKAGES = (
    "torch",
    "onnx",
    "ray",
    "pyarrow",
    "vehiclemodels",
    "foxglove",
    "asammdf",
    "duckdb",
)


def test_without_the_extras_every_command_parses_and_train_and_fleet_name_the_extra(tmp_path):
    """In a fresh process where no extra is installed (``import torch`` etc. fail): ``--help``
    builds every command's parser, and ``train`` and ``fleet`` answer with the line that says what
    to install (exit 2), not a traceback."""
    code = (
        "import sys\n"
        f"for m in {EXTRA_PACKAGES!r}:\n"
        "    sys.modules[m] = None\n"
        "from brakesense.cli import build_parser, main\n"
        "build_parser().format_help()\n"
        "print('train', main(['train', '--no-extra', '--epochs', '1']))\n"
        f"print('fleet', main(['fleet', {str(tmp_path)!r}, '--out', {str(tmp_path / 'o')!r}]))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "train 2" in r.stdout and "fleet 2" in r.stdout, r.stdout + r.stderr[-2000:]
    assert "pip install -e '.[train]'" in r.stderr and "brakesense[fleet]" in r.stderr
