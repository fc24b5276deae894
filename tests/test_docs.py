"""The documentation stands alone: no pointer outside the repository, links that resolve, a
README that stays a front page and a quickstart that runs."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

_ROOT = Path(__file__).resolve().parents[1]
# built from parts so that this file does not contain the strings it looks for
_NEEDLES = ("DESIGN" + ".md", ".." + "/shared")
_README_LIMIT = 15 * 1024
_FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.M | re.S)
_CODE_SPAN = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")  # http:, https:, mailto:, ...


def _tracked_files() -> list[Path]:
    try:
        proc = subprocess.run(["git", "ls-files", "-z"], cwd=_ROOT, capture_output=True,
                              timeout=60)
    except FileNotFoundError:
        pytest.skip("git is not installed")
    if proc.returncode != 0:
        pytest.skip(f"{_ROOT} is not a git checkout: {proc.stderr.decode().strip()}")
    names = [n for n in proc.stdout.decode().split("\0") if n]
    # a file deleted in the working tree but not yet in the index is not there to read
    return [_ROOT / n for n in names if (_ROOT / n).is_file()]


def _linked_docs() -> list[Path]:
    return [_ROOT / "README.md", _ROOT / "results" / "README.md",
            *sorted((_ROOT / "docs").glob("*.md"))]


def _relative_links(text: str) -> list[str]:
    text = _CODE_SPAN.sub("", _FENCE.sub("", text))  # code is not a link
    targets = []
    for target in _LINK.findall(text):
        if _EXTERNAL.match(target) or target.startswith("#"):
            continue
        targets.append(target.split("#", 1)[0])
    return targets


def test_no_tracked_file_points_outside_the_repository():
    offenders = []
    for path in _tracked_files():
        data = path.read_bytes()
        for needle in _NEEDLES:
            if needle.encode() in data:
                line = data[:data.index(needle.encode())].count(b"\n") + 1
                offenders.append(f"{path.relative_to(_ROOT)}:{line}: {needle}")
    assert not offenders, "files cite what a clone does not have:\n" + "\n".join(offenders)


def test_readme_is_a_front_page():
    size = len((_ROOT / "README.md").read_bytes())
    assert size <= _README_LIMIT, (
        f"README.md is {size} bytes, over {_README_LIMIT}: measured sections belong in "
        "results/README.md, reference material in docs/")


def test_link_finder_skips_code_and_external_links():
    text = ("[a](docs/a.md) `[b](no.md)` [c](https://x.org/c.md) [d](#top) ![e](f.png#x)\n"
            "```\n[g](no2.md)\n```\n")
    assert _relative_links(text) == ["docs/a.md", "f.png"]


@pytest.mark.parametrize("doc", _linked_docs(), ids=lambda p: str(p.relative_to(_ROOT)))
def test_relative_links_point_at_files_in_the_repository(doc):
    broken = []
    for target in _relative_links(doc.read_text()):
        resolved = (doc.parent / target).resolve()
        if not resolved.is_relative_to(_ROOT):
            broken.append(f"{target} (outside the repository)")
        elif not resolved.exists():
            broken.append(f"{target} (no such file)")
    assert not broken, f"{doc.relative_to(_ROOT)} links to: {broken}"


def test_readme_quickstart_runs(tmp_path, monkeypatch):
    readme = (_ROOT / "README.md").read_text()
    section = readme.split("## Quickstart", 1)
    assert len(section) == 2, "README.md has no '## Quickstart' section"
    match = re.search(r"```python\n(.*?)```", section[1], re.S)
    assert match, "README.md's quickstart has no python block"
    monkeypatch.chdir(tmp_path)  # the example saves a policy under the working directory
    namespace: dict = {}
    exec(compile(match.group(1), "README.md quickstart", "exec"), namespace)
    cfg, chunk = namespace["cfg"], namespace["chunk"]
    assert chunk.shape == (8, cfg.chunk, cfg.action_dim)
    assert (tmp_path / "my_policy" / "config.json").is_file()
