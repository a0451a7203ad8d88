"""The README and docs/ stand alone: no link or path outside the repository (a clone has no
../shared), and every repository path they name exists."""

import glob
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")  # markdown links and images
OUTSIDE = re.compile(r"\.\./shared|(?<![\w.])shared/(?:SPEC|DESIGN|paper)|/work/|\.\./(?:SPEC|DESIGN|paper)")
REPO_PATH = re.compile(r"`((?:acslwl_jax|docs|scripts|tests|benchmarks|notebooks|sweeps|conf)/[^`\s]*)`")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_link_outside_the_repository(page):
    text = page.read_text()
    assert not OUTSIDE.findall(text), f"{page.name} points outside the repository: {OUTSIDE.findall(text)}"
    for target in LINK.findall(text):
        if re.match(r"^(https?|mailto):|^#", target):
            continue
        resolved = (page.parent / target.split("#")[0]).resolve()
        assert resolved.is_relative_to(ROOT), f"{page.name} links {target}, outside the repository"
        assert resolved.exists(), f"{page.name} links {target}, which does not exist"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_repository_paths_named_in_the_docs_exist(page):
    stale = []
    for m in REPO_PATH.finditer(page.read_text()):
        path = m.group(1).rstrip(".,;:").split("::")[0]  # a pytest node id names its file
        if re.search(r"[<{]|NAME|\.\.\.", path):  # a placeholder, not a path
            continue
        found = glob.glob(str(ROOT / path)) if any(ch in path for ch in "*?[") else (ROOT / path).exists()
        if not found:
            stale.append(path)
    assert not stale, f"{page.name} names paths the repository does not have: {stale}"
