"""``lakefleet demo``: what it prints (each mission, the policies side by side, where the recording went) and
that a bad input is refused before anything slow (a network's loading) starts."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_demo_prints_each_mission_a_table_of_the_policies_and_where_it_recorded(tmp_path, capsys) -> None:
    from deploy.cli import DEMO_COLUMNS, main

    out = tmp_path / "demo"
    assert main(["demo", "--policy", "greedy", "--policy", "rss", "--episodes", "2", "--rerun", "save",
                 "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    for policy in ("greedy", "rss"):
        assert f"{policy}: 4 boats on ypacarai_58x38, model gp" in lines, lines
    played = [line for line in lines if line.startswith("mission ")]
    assert [line.split(":")[0] for line in played] == ["mission 0", "mission 1"] * 2, lines
    assert not any("episode" in line for line in lines), lines  # a mission is called a mission
    assert "mean over 2 missions (gp model, 4 boats on ypacarai_58x38):" in lines
    header = lines.index("| " + " | ".join(DEMO_COLUMNS) + " |")
    assert DEMO_COLUMNS[:5] == ("policy", "U(t=T)", "AER", "RMSE", "collisions")
    rows = [line.split(" | ") for line in lines[header + 2: header + 4]]
    assert [row[0] for row in rows] == ["| greedy", "| rss"], lines
    # the table's U is the mean of the missions' own lines
    finals = {policy: [float(line.split("final uncertainty ")[1].split()[0]) for line in played[k * 2: k * 2 + 2]]
              for k, policy in enumerate(("greedy", "rss"))}
    for row, policy in zip(rows, ("greedy", "rss"), strict=True):
        assert abs(float(row[1]) - sum(finals[policy]) / 2) <= 1e-4
    recording = out / "rerun" / "demo-0.rrd"
    assert lines[-1].startswith(f"recording: {recording}; open it with: lakefleet view {out}"), lines[-1]
    assert recording.is_file() and recording.stat().st_size > 0


def test_demo_refuses_a_bad_input_before_it_loads_a_network(tmp_path) -> None:
    """The default policies include the shipped network: a bad count or map is refused first, in one line,
    exit 2, with torch never imported and nothing written."""
    probe = ("import sys\nfrom deploy.cli import main\ncode = main(sys.argv[1:])\n"
             "print('torch imported' if 'torch' in sys.modules else 'torch not imported')\nsys.exit(code)\n")
    cases = [(["--episodes", "0"], "--episodes: must be >= 1 mission, got 0"),
             (["--episodes", "11"], "the default lake and fleet have 10 missions, got 11"),
             (["--map", "nosuch"], "map: 'nosuch'"),
             (["--agents", "5000"], "--agents: 5000 boats do not fit")]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [subprocess.Popen([sys.executable, "-c", probe, "demo", "--rerun", "save", *args], cwd=tmp_path, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for args, _ in cases]
    for (args, expected), proc in zip(cases, procs, strict=True):
        stdout, stderr = proc.communicate(timeout=240)
        assert proc.returncode == 2, (args, stdout, stderr)
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and expected in lines[0], (args, stderr)
        assert stdout.strip() == "torch not imported", (args, stdout)
    assert list(tmp_path.iterdir()) == []  # no runs/demo-TIME, no recording
