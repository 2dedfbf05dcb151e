"""The README's Python example runs as written, and the README keeps its promises about its own shape."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_starts_with_the_two_setup_commands_and_stays_short():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    first_block = re.search(r"```[a-z]*\n(.*?)```", text, re.S).group(1).strip().splitlines()
    assert len(first_block) == 2 and "flose demo" in first_block[0] and "pytest" in first_block[1]
    assert "../shared" not in text and not re.search(r"\bissue \d", text)


@pytest.mark.slow
def test_readme_python_example_runs_and_poses_the_can(monkeypatch, capsys):
    code = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    monkeypatch.chdir(README.parent)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)  # noqa: S102 - the README's own example
    pose = scope["pose"]
    assert pose.status == "ok" and pose.R.shape == (3, 3) and pose.t.shape == (3,)
    assert 900 < pose.t[2] < 1030  # the can stands about 965 mm from the camera (object.json's reference pose)
    assert "ok" in capsys.readouterr().out
