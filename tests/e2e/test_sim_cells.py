"""`pickcell sim` end to end, as a user runs it (a child process; the last stdout line is JSON)."""

import json
import subprocess
import tomllib

import pytest

from tests.conftest import FAST_CONFIG, REPO, pickcell_cmd

pytestmark = pytest.mark.integration


def test_sim_four_cells_through_one_router(tmp_path):
    r = subprocess.run([*pickcell_cmd(), "-q", "sim", "--config", str(FAST_CONFIG), "--deliveries", "1", "--cells", "4",
                        "--json",
                        "--base-host", "127.0.0.13", "--workdir", str(tmp_path)],
                       cwd=REPO, capture_output=True, text=True, timeout=500)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.returncode == 0, (out, r.stderr[-2000:])
    assert out["deliveries"] == 4 and out["loaded"] == 4
    assert sorted(j["cell_id"] for j in out["jobs"]) == ["cell-1-1", "cell-1-2", "cell-1-3", "cell-1-4"]
    assert all(j["pick_error_m"] <= 0.002 for j in out["jobs"])
    hosts = sorted(tomllib.loads((tmp_path / c / "cell.toml").read_text())["robot"]["host"]
                   for c in ("cell-1-1", "cell-1-2", "cell-1-3", "cell-1-4"))
    assert hosts == ["127.0.0.13", "127.0.0.14", "127.0.0.15", "127.0.0.16"]
