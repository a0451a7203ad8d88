"""The README's "From Python" block runs as written (it uses tiny overrides itself)."""

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks(section: str) -> list[str]:
    text = README.read_text()
    start = text.index(f"## {section}\n")
    end = text.find("\n## ", start + 1)
    return re.findall(r"```python\n(.*?)```", text[start:end if end > 0 else None], re.S)


def test_from_python_section_executes(capsys):
    blocks = _python_blocks("From Python")
    assert len(blocks) == 1 and "ax.run(" in blocks[0] and "ax.load_sweep(" in blocks[0]
    namespace: dict = {}
    exec(compile(blocks[0], str(README) + ":From Python", "exec"), namespace)
    out = capsys.readouterr().out
    assert "rate_detected" in out and "surprise.alpha" in out
    assert namespace["back"].seeds.equals(namespace["r"].seeds)
    assert set(namespace["runs"]["surprise.alpha"]) == {0.01, 0.2}
