"""The README's API tour runs as written."""

import re
from pathlib import Path


def test_api_tour_runs():
    """The first Python block of the README executes without error."""
    text = (Path(__file__).parents[1] / "README.md").read_text()
    block = re.findall(r"```python\n(.*?)```", text, re.S)[0]
    ns: dict = {}
    exec(compile(block, "README.md", "exec"), ns)
    assert ns["dls"].shape == (3, 6)
    assert ns["l_safe"].shape == (6,)
