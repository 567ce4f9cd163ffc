"""The [amr] example of docs/vda5050.md is a valid table (so the page cannot rot)."""

from __future__ import annotations

import re
import tomllib

from schemas.config import parse_config
from tests.conftest import EXAMPLE_CONFIG, REPO


def test_the_documented_amr_table_loads():
    text = (REPO / "docs" / "vda5050.md").read_text(encoding="utf-8")
    (block,) = re.findall(r"```toml\n(.*?)```", text, flags=re.S)
    data = tomllib.loads(EXAMPLE_CONFIG.read_text(encoding="utf-8") + "\n" + block)
    amr = parse_config(data, "docs/vda5050.md").amr
    assert amr.station == "mill-1-drop" and amr.load_types == {"EPAL": "red-puck"} and len(amr.vehicles) == 2
