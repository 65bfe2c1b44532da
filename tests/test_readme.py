"""The README's Python example runs as written (at a smaller batch and fewer iterations)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_example_runs(tmp_path, monkeypatch):
    text = (ROOT / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S)[1]
    small = code.replace("batch_size=256", "batch_size=8").replace("range(8)", "range(2)")
    assert small != code  # the sizes the example names are still there to shrink
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(small, "README.md", "exec"), scope)
    assert scope["stats"]["num_kernels"] > 0 and (tmp_path / "policy.pt").is_file()
    assert scope["action"] in (0, 1)
