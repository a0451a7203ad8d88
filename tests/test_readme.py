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
    assert "p (Holm)" in out and "detected, epoch 0" in out  # the comparison's table
    assert "('seed', 'BT_next', 'BT', 'SF', 'SA', 'HV')" in out  # named CPT axes
    assert namespace["back"].seeds.equals(namespace["r"].seeds)
    assert set(namespace["runs"]["surprise.alpha"]) == {0.01, 0.2}


def test_readme_starts_with_the_two_set_up_commands():
    text = README.read_text()
    block = re.search(r"## Quickstart\n\n```bash\n(.*?)```", text, re.S).group(1)
    assert block.splitlines() == ['python3 -m pip install -e . && acslwl-run',
                                  'python3 -m pip install -e ".[dev]" && python3 -m pytest']
    assert text.index("## Quickstart") < text.index("```")  # the first code block of the README


def test_two_configurations_section_runs_compare_and_mlflow():
    text = README.read_text()
    start = text.index("## Two configurations side by side\n")
    section = text[start:text.find("\n## ", start + 1)]
    assert section.count("acslwl-run ") == 2 and "+logger=mlflow" in section
    assert "acslwl-compare runs/p02 runs/p05" in section and "mlflow ui" in section
