"""The README's Python examples run as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_quick_start_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    scripts = [b for b in blocks if not b.lstrip().startswith(">>>")]
    assert scripts, "the README has a quick start"
    for script in scripts:
        namespace = {}
        exec(compile(script, str(README), "exec"), namespace)
        if "backward()" in script:
            # The quick start ends with a backward pass through every op it shows.
            assert namespace["target"].grad is not None and namespace["depth"].grad is not None
    assert any("load_manydepth" in script for script in scripts)
